# Shared by every rule: the typed config, the mesh table, paths, and the batch summary.
import json
import sys

from sdfbake.pipeline.config import from_dict
from sdfbake.pipeline.sources import resolve_inputs
from sdfbake.pipeline import workflow as wf

CFG = from_dict(config, "workflow config")
OUT = CFG.output.rstrip("/") or "."
PY = sys.executable
SOURCES = {s.name: s.path for s in resolve_inputs(CFG.inputs)}
STAGE_OUTPUT = {
    "repair": "repair.json",
    "sdf": "sdf.json",
    "tile": "bake.json",
}

wildcard_constraints:
    name="[A-Za-z0-9._-]+",


def mesh_dir(name):
    return f"{OUT}/{name}"


def final_targets():
    last = CFG.stop_after if CFG.stop_after in STAGE_OUTPUT else "tile"
    return [f"{mesh_dir(n)}/{STAGE_OUTPUT[last]}" for n in SOURCES]


def source_input(wildcards):
    # A missing file is not a DAG error: the repair stage reports it and the batch goes on.
    p = SOURCES[wildcards.name]
    return [str(p)] if p.exists() else []


def stage_cfg(section):
    return json.dumps(config.get(section, {}), sort_keys=True)


def stage_cmd(stage):
    return (
        f"{PY} -m sdfbake.pipeline.stages {stage} --src {{params.src:q}} "
        "--out-dir {params.out_dir:q} --cfg {params.cfg:q} --threads {threads} > {log:q} 2>&1"
    )


def finish_batch():
    wf.write_summary(OUT, SOURCES)
