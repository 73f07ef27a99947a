rule turntable:
    """Render the baked grid with the compiled frustum tracer: frames, EXRs, sheet, GIF, stats."""
    input:
        grid=f"{OUT}/{{name}}/sdf.safetensors",
    output:
        render=f"{OUT}/{{name}}/turntable/render.json",
        sheet=f"{OUT}/{{name}}/turntable/contact_sheet.png",
        gif=f"{OUT}/{{name}}/turntable/turntable.gif",
    log:
        f"{OUT}/{{name}}/logs/turntable.log",
    params:
        src=lambda wc: str(SOURCES[wc.name]),
        out_dir=lambda wc: mesh_dir(wc.name),
        cfg=stage_cfg("render"),
    group:
        "mesh"
    threads: 2
    resources:
        mem_mb=1000 + CFG.render.size**2 * 60 // 2**20,
        runtime=30,
    shell:
        stage_cmd("turntable")
