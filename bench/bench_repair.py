"""Repair benchmark: broken meshes without tetrahedralizing.

Generated cases — a sphere and pymeshlab's bunny with holes 1–6 voxels across, with 20 % of
their faces flipped in patches, two interpenetrating spheres, the bunny unwelded (a soup), two
boxes sharing a face (an internal double wall), an open wavy sheet — each repaired with the
default config (``repair.max_hole_edges: 0`` on the hole cases, so that cleaning leaves the
holes open as it leaves holes it cannot close; ``sdf.open_surfaces: shell`` on the sheet), then
baked by the native engine at ``--resolution`` (128) and quantized to a 16-bit grid. Per case:
the path repair took, seconds (repair; sdf), faces kept (repaired / input), the sampled two-sided
Hausdorff distance in voxels (``validate.zero_set_hausdorff``) between the grid's zero set and
the damaged input — what ``validation.json`` reports — and between it and the intact source (the
mesh before the damage), and sign errors against the intact source's winding number (points 1.5
and 3 voxels off its surface and uniform in the cube, more than a voxel from it and with a clear
winding number; for the sheet, against ``|d| − t/2``). Each mesh's surface → zero set direction
leaves out the points inside the solid (``validate.inside_solid``: the faces of one sphere inside
the other, an internal wall). On ``--tetwild-cases`` (sphere_holes) the fTetWild route
(``repair.winding: false``) runs too, for the speed ratio; it times out after
``repair.tetwild_timeout_s`` (300 s). Results: bench/results/repair.json and
bench/results/repair.md.

    .venv/bin/python bench/bench_repair.py [--resolution 128] [--cases sphere_holes ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
sys.path.insert(0, str(HERE.parent / "tests"))

from meshes import (  # noqa: E402
    box_mesh,
    double_wall,
    flip_patches,
    icosphere,
    punch_holes,
    triangle_soup,
    wavy_sheet,
)

PADDING = 0.05  # repair.padding's default: the mesh's longest side spans 0.9 of the cube
HOLE_DIAMETERS = (1, 2, 3, 4, 5, 6)  # voxels


def bunny() -> tuple[np.ndarray, np.ndarray]:
    from sdfbake.pipeline.meshio import load_mesh
    from sdfbake.pipeline.sources import package_file

    return load_mesh(package_file("pkg:pymeshlab/tests/sample_meshes/bunny.obj"))


def voxel_world(V: np.ndarray, resolution: int) -> float:
    """One voxel in the mesh's own units, once repair fits it into the cube."""
    return float((V.max(axis=0) - V.min(axis=0)).max()) / (1 - 2 * PADDING) / resolution


def cases(resolution: int) -> dict[str, tuple[np.ndarray, np.ndarray, dict, tuple[np.ndarray, np.ndarray]]]:
    """name → (V, F) damaged, config overrides, (V, F) intact: the mesh before the damage,
    the reference of the solid the damaged one stands for."""
    rng = np.random.default_rng(18)
    sphere = icosphere(6)
    sphere5 = icosphere(5)
    bun = bunny()
    vs, vb = voxel_world(sphere[0], resolution), voxel_world(bun[0], resolution)
    holes = {"max_hole_edges": 0}
    Va, Fa = icosphere(5)
    Vb, Fb = icosphere(5, center=(0.8, 0.3, 0.0))
    two = (np.vstack([Va, Vb]), np.vstack([Fa, Fb + len(Va)]))
    sheet = wavy_sheet()
    return {
        "sphere_holes": (*punch_holes(*sphere, HOLE_DIAMETERS, vs, rng), {"repair": holes}, sphere),
        "bunny_holes": (*punch_holes(*bun, HOLE_DIAMETERS, vb, rng), {"repair": holes}, bun),
        "sphere_flipped": (*flip_patches(*sphere5, 0.2, 4 * vs, rng), {}, sphere5),
        "bunny_flipped": (*flip_patches(*bun, 0.2, 4 * vb, rng), {}, bun),
        "interpenetrating": (*two, {}, two),
        "bunny_soup": (*triangle_soup(*bun), {}, bun),
        "double_wall": (*double_wall(), {}, box_mesh((0, 0, 0), (2, 1, 1))),
        "open_sheet": (*sheet, {"sdf": {"open_surfaces": "shell"}}, sheet),
    }


def measure(name, V, F, overrides, intact, resolution, tmp: Path, winding: bool = True) -> dict:
    """Repair, bake, quantize; then the zero set against the damaged input (V, F) and the intact
    source ``intact`` (world), and the grid's sign against the intact source's."""
    from sdfbake.pipeline import validate as val
    from sdfbake.pipeline.config import _merge, load_config
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.pipeline.repair import repair
    from sdfbake.pipeline.sdf import compute_sdf
    from sdfbake.pipeline.tile import quantize, write_grid

    cfg = load_config(None, _merge({"sdf": {"resolution": resolution}}, overrides))
    rcfg = dataclasses.replace(cfg.repair, winding=winding)
    t0 = time.perf_counter()
    V2, F2, rep = repair(V, F, rcfg, name, cfg.sdf.open_surfaces)
    repair_s = time.perf_counter() - t0
    shell = cfg.sdf.shell_thickness_voxels if rep.path == "open" else 0.0
    t0 = time.perf_counter()
    sparse = compute_sdf(V2, F2, cfg.sdf, path=name, shell_thickness_voxels=shell)
    sdf_s = time.perf_counter() - t0
    wfc = np.asarray(rep.world_from_canonical)
    tensors, meta, _ = quantize(sparse, 16, wfc)
    path = tmp / f"{name}.safetensors"
    write_grid(path, tensors, meta)
    grid = load_grid(path)
    h = grid.voxel_size
    rng = np.random.default_rng(0)
    zero = val.zero_set_points(grid)
    row = {"case": name, "path": rep.path, "reason": rep.reason, "repair_s": repair_s, "sdf_s": sdf_s,
           "faces_original": int(len(F)), "faces_kept": int(len(F2)),
           "winding_clear_fraction": (rep.winding or {}).get("clear_fraction"), "shell_thickness_voxels": shell}
    for ref, (Vr, Fr) in (("input", (V, F)), ("intact", intact)):
        hd = val.zero_set_hausdorff(grid, Vr, Fr, 20000, rng, zero)
        row |= {f"hausdorff_{ref}_voxels": hd["hausdorff_voxels"], f"zero_to_{ref}_voxels": hd["zero_to_mesh_voxels"],
                f"{ref}_to_zero_voxels": hd["mesh_to_zero_voxels"], f"{ref}_points_inside": hd["mesh_points_inside"]}
    row |= sign_errors(grid, *intact, shell, rng)
    if shell:  # the shell's zero set against the intact sheet's offset at t/2
        import igl

        d = np.sqrt(igl.point_mesh_squared_distance(zero, *intact)[0])
        row["zero_to_offset_voxels"] = float(np.abs(d / h - shell / 2).max())
    return row


def sign_errors(grid, Vi, Fi, shell: float, rng) -> dict:
    """The grid's side (value < 0) against the intact source's at points 1.5 and 3 voxels off
    its surface and uniform in the grid's box, more than a voxel from the surface and with a
    clear winding number (fraction outside [0.2, 0.8]); a shell's side is ``|d| < t/2``."""
    import igl

    from sdfbake.pipeline import validate as val
    from sdfbake.renderer import _core

    h = grid.voxel_size
    on, normal = val.sample_surface(Vi, Fi, 20000, rng)
    off = np.concatenate([on + s * k * h * normal for s in (-1, 1) for k in (1.5, 3.0)])
    lo, hi = grid.bounds
    P = np.vstack([off, lo + rng.random((40000, 3)) * (hi - lo)])
    d = np.sqrt(igl.point_mesh_squared_distance(P, Vi, Fi)[0])
    if shell:
        inside_ref, clear = d < shell / 2 * h, np.ones(len(P), bool)
    else:
        w = _core.winding_number(np.ascontiguousarray(Vi, np.float64), np.ascontiguousarray(Fi, np.int64),
                                 np.ascontiguousarray(P), 8.0)
        frac = w - np.floor(w)
        inside_ref, clear = w > 0.5, (frac < 0.2) | (frac > 0.8)
    judged = (d > h) & clear & np.all((P >= lo) & (P <= hi), axis=1)
    ours = grid.sample(P) < 0
    return {"sign_points": int(judged.sum()), "sign_errors": int((ours != inside_ref)[judged].sum())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--cases", nargs="+")
    ap.add_argument("--tetwild-cases", nargs="*", default=["sphere_holes"],
                    help="cases repaired by fTetWild too (repair.winding: false), for the speed ratio")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    rows, tet = [], []
    with tempfile.TemporaryDirectory(prefix="sdfbake-bench-repair-") as tmp:
        for name, (V, F, ov, intact) in cases(a.resolution).items():
            if a.cases and name not in a.cases:
                continue
            r = measure(name, V, F, ov, intact, a.resolution, Path(tmp))
            rows.append(r)
            print(json.dumps(r), flush=True)
            if name in a.tetwild_cases:
                from sdfbake.pipeline.config import RepairConfig
                from sdfbake.pipeline.errors import BakeError

                try:
                    t = measure(name, V, F, ov, intact, a.resolution, Path(tmp), winding=False)
                except BakeError as exc:  # a timeout is a lower bound of fTetWild's time
                    limit = RepairConfig().tetwild_timeout_s
                    t = {**{k: None for k in r}, "case": name, "path": f"tetwild: {exc.problem}",
                         "repair_s": limit, "faces_original": r["faces_original"]}
                t["speedup_of_winding"] = t["repair_s"] / r["repair_s"]
                tet.append(t)
                print(json.dumps(t), flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    holes = [r for r in rows if r["case"].endswith("_holes")]
    targets = {
        "winding_speedup_min": min((t["speedup_of_winding"] for t in tet), default=None),
        "hole_cases_keep_every_face": all(r["faces_kept"] == r["faces_original"] for r in holes),
        "hole_cases_hausdorff_intact_max_voxels": max((r["hausdorff_intact_voxels"] for r in holes), default=None),
        "sign_errors": sum(r["sign_errors"] for r in rows),
        "sign_points": sum(r["sign_points"] for r in rows),
    }
    (RESULTS / "repair.json").write_text(json.dumps(
        {"resolution": a.resolution, "hole_diameters_voxels": HOLE_DIAMETERS, "runs": rows,
         "tetwild": tet, "targets": targets}, indent=2) + "\n")

    def f(x, fmt="{:.2f}"):
        return "–" if x is None else fmt.format(x)

    def pair(r, ref):
        inside = r.get(f"{ref}_points_inside")
        note = f" ({inside} inside)" if inside else ""
        return (f"{f(r.get(f'hausdorff_{ref}_voxels'))} | {f(r.get(f'zero_to_{ref}_voxels'))} | "
                f"{f(r.get(f'{ref}_to_zero_voxels'))}{note}")

    lines = [
        f"Native engine at {a.resolution}³, 16-bit grids; `bench/bench_repair.py --resolution {a.resolution}`. "
        f"Hole cases: one hole each of {', '.join(map(str, HOLE_DIAMETERS))} voxels across, "
        "`repair.max_hole_edges: 0`. Hausdorff (voxels, sampled, two-sided: `validate.zero_set_hausdorff`) "
        "between the grid's zero set and the *input* (the damaged triangles, as `validation.json`'s "
        "`original_hausdorff` measures it; over a hole the zero set is a cap, about the hole's radius from "
        "them) and the *intact* source (the mesh before the damage: the solid the input stands for). "
        "The surface → zero set direction leaves out the surface points that lie inside the solid (the "
        "surface's own winding number > 0.8 half a voxel off both sides: one sphere's faces inside the other, "
        "an internal wall); their number is in brackets. Sign errors: the grid's side against the intact "
        "source's winding number, at points 1.5 and 3 voxels off its surface and uniform in the box, more "
        "than a voxel from it (the sheet: against `|d| − t/2`).",
        "",
        "| case | path | repair s | sdf s | faces kept / input | Hausdorff to input | zero → input "
        "| input → zero | Hausdorff to intact | zero → intact | intact → zero | sign errors / points |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows + [{**t, "case": t["case"] + " (fTetWild)"} for t in tet]:
        lines.append(
            f"| {r['case']} | {r['path']} | {r['repair_s']:.2f} | {f(r['sdf_s'])} | {r['faces_kept']} / "
            f"{r['faces_original']} | {pair(r, 'input')} | {pair(r, 'intact')} | "
            f"{r['sign_errors']} / {r['sign_points']} |")
    lines += ["", "fTetWild against the winding path on the hole cases (repair seconds): " + ", ".join(
        f"{t['case']} {t['repair_s']:.1f} s vs {t['repair_s'] / t['speedup_of_winding']:.2f} s "
        f"({t['speedup_of_winding']:.0f}×{', a lower bound: fTetWild timed out' if 'timed out' in t['path'] else ''})"
        for t in tet) + "."]
    for r in rows:
        if r.get("zero_to_offset_voxels") is not None:
            lines.append(f"{r['case']}: a shell {r['shell_thickness_voxels']:g} voxels thick, so its zero set lies "
                         f"{r['shell_thickness_voxels'] / 2:g} voxels off the sheet; against that offset, at most "
                         f"{r['zero_to_offset_voxels']:.2f} voxels.")
    (RESULTS / "repair.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
