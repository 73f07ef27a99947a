# Shared by every rule: the typed config, the mesh table, paths, and the batch summary.
import json
import os
import sys
from pathlib import Path

from sdfbake.pipeline.config import from_dict
from sdfbake.pipeline.freshness import batch_stages
from sdfbake.pipeline.sources import resolve_inputs
from sdfbake.pipeline import workflow as wf

CFG = from_dict(config, "workflow config")
OUT = CFG.output.rstrip("/") or "."
P = "" if OUT == "." else f"{OUT}/"  # path prefix of every output (Snakemake dislikes "./")
PY = sys.executable
SOURCES = {s.name: s.path for s in resolve_inputs(CFG.inputs)}
SHARD_SIZE = CFG.batch.shard_size_for(len(SOURCES))
SHARDED = SHARD_SIZE > 1
JOBS = "stage" if CFG.batch.jobs == "stage" else "chain"  # `sdfbake bake` resolves auto
STAGE_OUTPUT = wf.STAGE_MARKERS

wildcard_constraints:
    name=r"[\w.-]+",  # sources.safe_name: Unicode letters and digits, "_", ".", "-"


def mesh_dir(name):
    return f"{P}{name}"


def final_targets():
    if SHARDED:
        return [f"{P}shards/{k}.json" for k in SHARDS]
    targets = [f"{mesh_dir(n)}/{STAGE_OUTPUT[CFG.stop_after]}" for n in SOURCES]
    if "samples" in batch_stages(config) and CFG.stop_after != "samples":
        targets += [f"{mesh_dir(n)}/{STAGE_OUTPUT['samples']}" for n in SOURCES]
    return targets


def source_input(wildcards):
    # A missing file is not a DAG error: the repair stage reports it and the batch goes on.
    p = SOURCES[wildcards.name]
    return [str(p)] if p.exists() else []


def stage_cfg(section):
    from sdfbake.pipeline.freshness import stage_section

    return json.dumps(stage_section(config, section), sort_keys=True)


def runtime_min(stage):
    """The scheduler's runtime (minutes) for a stage: its wall-clock limit, rounded up."""
    return int(CFG.stage_limits(stage)[0] // 60) + 1


def stage_cmd(stage):
    # The stage supervises itself: killed and recorded past its wall-clock or memory limit.
    limit_s, mem_mb = CFG.stage_limits(stage)
    return (
        f"{PY} -m sdfbake.pipeline.stages {stage} --src {{params.src:q}} "
        "--out-dir {params.out_dir:q} --cfg {params.cfg:q} --threads {threads} "
        f"--timeout-s {limit_s:g} --mem-mb {mem_mb} > {{log:q}} 2>&1"
    )


def write_if_changed(path, text):
    """Write ``text`` to ``path`` (atomically) unless it already holds it: its mtime then
    stays, and so do the jobs that read it."""
    from sdfbake.pipeline.atomic import write_bytes

    p = Path(path)
    if not p.exists() or p.read_text() != text:
        write_bytes(p, text.encode())


def finish_batch():
    # `sdfbake bake` writes the summary and the report itself once the engine has stopped
    if os.environ.get(wf.SUMMARY_BY_CALLER) != "1":
        wf.finish_batch(OUT, SOURCES, config)
