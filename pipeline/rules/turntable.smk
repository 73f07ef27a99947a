rule turntable:
    """Render the baked grid with the compiled frustum tracer: frames, EXRs, sheet, GIF, stats."""
    input:
        grid=f"{P}{{name}}/sdf.safetensors",
    output:
        render=f"{P}{{name}}/turntable/render.json",
        sheet=f"{P}{{name}}/turntable/contact_sheet.png",
        gif=f"{P}{{name}}/turntable/turntable.gif",
    log:
        f"{P}{{name}}/logs/turntable.log",
    params:
        src=lambda wc: str(SOURCES[wc.name]),
        out_dir=lambda wc: mesh_dir(wc.name),
        cfg=stage_cfg("render"),
    group:
        "mesh"
    threads: 2
    resources:
        mem_mb=1000 + CFG.render.size**2 * 60 // 2**20,
        runtime=runtime_min("turntable"),
    shell:
        stage_cmd("turntable")
