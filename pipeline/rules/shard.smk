# Large batches: one job runs every stage for a shard of meshes (sdfbake.pipeline.stages shard),
# skipping the stages already complete, so the DAG stays small and a cluster sees few jobs.
import yaml

SHARD_DIR = f"{P}shards"

_names = sorted(SOURCES)
SHARDS = {
    f"{i // SHARD_SIZE:05d}": [[n, str(SOURCES[n])] for n in _names[i : i + SHARD_SIZE]]
    for i in range(0, len(_names), SHARD_SIZE)
}
write_if_changed(f"{SHARD_DIR}/config.yaml", yaml.safe_dump(CFG.to_dict(), sort_keys=True))
for _k, _meshes in SHARDS.items():
    write_if_changed(f"{SHARD_DIR}/{_k}.meshes.json", json.dumps(_meshes, indent=0))


rule bake_shard:
    """Every stage up to stop_after for one shard of meshes; the output lists how each ended."""
    wildcard_constraints:
        shard="[0-9]+",
    input:
        meshes=f"{SHARD_DIR}/{{shard}}.meshes.json",
        config=f"{SHARD_DIR}/config.yaml",
    output:
        f"{SHARD_DIR}/{{shard}}.json",
    log:
        f"{SHARD_DIR}/logs/{{shard}}.log",
    threads: 2
    resources:
        mem_mb=wf.sdf_mem_mb(CFG.sdf.resolution, CFG.sdf.band_voxels),
        runtime=lambda wc, input: 5 * len(SHARDS[wc.shard]) + 10,
    shell:
        f"{PY} -m sdfbake.pipeline.stages shard --shard-file {{input.meshes:q}} "
        "--config {input.config:q} --out {output:q} --threads {threads} > {log:q} 2>&1"
