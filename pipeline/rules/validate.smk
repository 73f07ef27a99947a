rule validate:
    """Stage 5: check the grid and its turntable against the repaired mesh (Embree renders,
    libigl distances). A grid that fails its thresholds still succeeds here: validation.json
    says passed=false and why, and the summary flags the mesh "invalid"."""
    input:
        grid=f"{P}{{name}}/sdf.safetensors",
        bake=f"{P}{{name}}/bake.json",
        ply=f"{P}{{name}}/repaired.ply",
        repair=f"{P}{{name}}/repair.json",
        render=f"{P}{{name}}/turntable/render.json",
    output:
        report=f"{P}{{name}}/validation.json",
    log:
        f"{P}{{name}}/logs/validate.log",
    params:
        src=lambda wc: str(SOURCES[wc.name]),
        out_dir=lambda wc: mesh_dir(wc.name),
        cfg=stage_cfg("validate"),
    group:
        "mesh"
    threads: 2
    resources:
        # measured: 360 MB peak for a 10k-face mesh at 512² × 36 (frames are read one at a time)
        mem_mb=lambda wc: int(1000 + 4 * CFG.render.frames * (CFG.render.size / 512) ** 2),
        runtime=runtime_min("validate"),
    shell:
        stage_cmd("validate")
