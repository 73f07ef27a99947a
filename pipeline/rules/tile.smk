TILE_OUTPUTS = {"grid": f"{P}{{name}}/sdf.safetensors", "bake": f"{P}{{name}}/bake.json"}
if CFG.tile.vdb:
    TILE_OUTPUTS["vdb"] = f"{P}{{name}}/sdf.vdb"


rule tile:
    """Stage 3: quantize & tile into sdf.safetensors, write sdf.vdb, record bake.json."""
    input:
        exact=f"{P}{{name}}/sdf_exact.npz",
        sdf=f"{P}{{name}}/sdf.json",
        repair=f"{P}{{name}}/repair.json",
    output:
        **TILE_OUTPUTS,
    log:
        f"{P}{{name}}/logs/tile.log",
    params:
        src=lambda wc: str(SOURCES[wc.name]),
        out_dir=lambda wc: mesh_dir(wc.name),
        cfg=stage_cfg("tile"),
    group:
        "mesh"
    threads: 1
    resources:
        mem_mb=wf.sdf_mem_mb(CFG.sdf.resolution, CFG.sdf.band_voxels),
        runtime=runtime_min("tile"),
    shell:
        stage_cmd("tile")
