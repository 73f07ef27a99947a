# Local batches (batch.jobs: chain): one job per mesh runs its whole chain in one warm process
# (sdfbake.pipeline.stages chain), while each stage still runs in its own supervised process
# under its own limits. Under `sdfbake bake` that process is a fork of the bake's warm server
# (sdfbake.pipeline.forkserver): the interpreter and the imports are paid once a bake; under
# plain `snakemake` the job's own, once a mesh. Stages already
# current are skipped (sdfbake.pipeline.freshness), so a changed config redoes only what it
# changes.
import hashlib

import yaml

CHAIN_CONFIG = f"{P}logs/workflow-config.yaml"
write_if_changed(CHAIN_CONFIG, yaml.safe_dump(CFG.to_dict(), sort_keys=True))
# what the stages run with (not the inputs or the output folder): a change reruns the chain
_CHAIN_STAGES = {k: v for k, v in CFG.to_dict().items() if k not in ("inputs", "output")}
CHAIN_PARAMS = hashlib.sha256(json.dumps(_CHAIN_STAGES, sort_keys=True).encode()).hexdigest()


def chain_threads():
    """Threads of a chain job: more meshes than cores get one core each (most of a chain is
    serial: Python, libigl, encoders), so meshes run side by side; fewer share the cores (≤ 2,
    like the stage rules)."""
    try:
        cores = int(workflow.cores)
    except Exception:  # no --cores (a dry run without one)
        return 2
    return max(1, min(2, cores // max(1, len(SOURCES))))


def chain_outputs():
    outs = [STAGE_OUTPUT[CFG.stop_after]]
    if "samples" in batch_stages(config) and CFG.stop_after != "samples":
        outs.append(STAGE_OUTPUT["samples"])
    return [f"{P}{{name}}/{o}" for o in outs]


rule chain:
    """Every stage up to stop_after for one mesh: repair → sdf → tile (→ samples) → turntable
    → validate, each supervised in a fork of the job's process."""
    input:
        source_input,
    output:
        chain_outputs(),
    log:
        f"{P}{{name}}/logs/chain.log",
    params:
        src=lambda wc: str(SOURCES[wc.name]),
        out_dir=lambda wc: mesh_dir(wc.name),
        stages=CHAIN_PARAMS,
        config_file=CHAIN_CONFIG,
    threads: chain_threads()
    resources:
        mem_mb=wf.sdf_mem_mb(CFG.sdf.resolution, CFG.sdf.band_voxels, CFG.sdf.workers or 2, CFG.sdf.engine),
        runtime=sum(runtime_min(s) for s in batch_stages(config)),
    shell:
        f"{PY} -m sdfbake.pipeline.stages chain --src {{params.src:q}} --out-dir {{params.out_dir:q}} "
        "--config {params.config_file:q} --threads {threads} > {log:q} 2>&1"
