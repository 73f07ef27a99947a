TILE_OUTPUTS = {"grid": f"{OUT}/{{name}}/sdf.safetensors", "bake": f"{OUT}/{{name}}/bake.json"}
if CFG.tile.vdb:
    TILE_OUTPUTS["vdb"] = f"{OUT}/{{name}}/sdf.vdb"


rule tile:
    """Stage 3: quantize & tile into sdf.safetensors, write sdf.vdb, record bake.json."""
    input:
        exact=f"{OUT}/{{name}}/sdf_exact.npz",
        sdf=f"{OUT}/{{name}}/sdf.json",
        repair=f"{OUT}/{{name}}/repair.json",
    output:
        **TILE_OUTPUTS,
    log:
        f"{OUT}/{{name}}/logs/tile.log",
    params:
        src=lambda wc: str(SOURCES[wc.name]),
        out_dir=lambda wc: mesh_dir(wc.name),
        cfg=stage_cfg("tile"),
    group:
        "mesh"
    threads: 1
    resources:
        mem_mb=wf.sdf_mem_mb(CFG.sdf.resolution),
        runtime=30,
    shell:
        stage_cmd("tile")
