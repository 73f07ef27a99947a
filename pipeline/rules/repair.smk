rule repair:
    """Stage 1: load, clean with pymeshlab (fTetWild fallback), fit into the unit cube."""
    input:
        source_input,
    output:
        ply=f"{P}{{name}}/repaired.ply",
        report=f"{P}{{name}}/repair.json",
    log:
        f"{P}{{name}}/logs/repair.log",
    params:
        src=lambda wc: str(SOURCES[wc.name]),
        out_dir=lambda wc: mesh_dir(wc.name),
        cfg=stage_cfg("repair"),
    group:
        "mesh"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=runtime_min("repair"),
    shell:
        stage_cmd("repair")
