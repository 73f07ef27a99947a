rule samples:
    """Optional stage (samples.enabled): near-surface and uniform training samples with exact
    signed distances (libigl) and the bake's winding-number sides → samples.npz."""
    input:
        ply=f"{P}{{name}}/repaired.ply",
        repair=f"{P}{{name}}/repair.json",
        bake=f"{P}{{name}}/bake.json",
    output:
        samples=f"{P}{{name}}/samples.npz",
        report=f"{P}{{name}}/samples.json",
    log:
        f"{P}{{name}}/logs/samples.log",
    params:
        src=lambda wc: str(SOURCES[wc.name]),
        out_dir=lambda wc: mesh_dir(wc.name),
        cfg=stage_cfg("samples"),
    group:
        "mesh"
    threads: 2
    resources:
        # measured: ~300 B a sample at peak (points, distances, libigl's closest points)
        mem_mb=lambda wc: int(500 + 300 * (CFG.samples.near + CFG.samples.uniform) / 2**20),
        runtime=runtime_min("samples"),
    shell:
        stage_cmd("samples")
