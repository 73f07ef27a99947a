rule validate:
    """Stage 5: check the grid and its turntable against the repaired mesh (Embree renders,
    libigl distances). A grid that fails its thresholds still succeeds here: validation.json
    says passed=false and why, and the summary flags the mesh "invalid"."""
    input:
        grid=f"{OUT}/{{name}}/sdf.safetensors",
        bake=f"{OUT}/{{name}}/bake.json",
        ply=f"{OUT}/{{name}}/repaired.ply",
        repair=f"{OUT}/{{name}}/repair.json",
        render=f"{OUT}/{{name}}/turntable/render.json",
    output:
        report=f"{OUT}/{{name}}/validation.json",
    log:
        f"{OUT}/{{name}}/logs/validate.log",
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
        runtime=30,
    shell:
        stage_cmd("validate")
