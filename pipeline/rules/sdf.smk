rule sdf:
    """Stage 2: exact sparse signed distance (sdf.engine: the native kernel or libigl; winding-number sign)."""
    input:
        ply=f"{P}{{name}}/repaired.ply",
        report=f"{P}{{name}}/repair.json",
    output:
        exact=temp(f"{P}{{name}}/sdf_exact.npz"),
        report=f"{P}{{name}}/sdf.json",
    log:
        f"{P}{{name}}/logs/sdf.log",
    params:
        src=lambda wc: str(SOURCES[wc.name]),
        out_dir=lambda wc: mesh_dir(wc.name),
        cfg=stage_cfg("sdf"),
    group:
        "mesh"
    threads: CFG.sdf.workers or 2
    resources:
        mem_mb=wf.sdf_mem_mb(CFG.sdf.resolution, CFG.sdf.band_voxels, CFG.sdf.workers or 2, CFG.sdf.engine),
        runtime=runtime_min("sdf"),
    shell:
        stage_cmd("sdf")
