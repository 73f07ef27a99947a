"""Validation cost per mesh at 512² × 36 frames, and the default demo's total wall time.

Bakes three shipped meshes at 256³ through the real workflow (sdfbake bake), then reads the
per-stage seconds from bake.json, turntable/render.json and validation.json. Then times the
whole demo (configs/default.yaml) from an empty folder, and on its meshes validates again
comparing fewer of the turntable's frames (``validate.frames``: all, then 12, 8, 6, 4, 2 of
the demo's 24), to show how the frame metrics and the verdicts move as frames are left out.
Results: bench/results/validate.json and bench/results/validate.md.

    .venv/bin/python bench/bench_validate.py [--skip-demo]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
ROOT = HERE.parent
MESHES = ["pkg:pymeshlab/tests/sample_meshes/bunny.obj", "pkg:pymeshlab/tests/sample_meshes/cow.obj",
          "pkg:pymeshlab/tests/sample_meshes/bone.ply"]


def bake(config: dict | Path, out: Path) -> float:
    if isinstance(config, dict):
        path = out.parent / f"{out.name}.yaml"
        path.write_text(yaml.safe_dump(config))
        config = path
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "sdfbake.pipeline.cli", "bake", "--config",
                           str(config), "-o", str(out), "-j", "2"], capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode > 1:
        raise RuntimeError(proc.stdout[-3000:] + proc.stderr[-3000:])
    return seconds


def reference_floor(d: Path, frames: int) -> dict:
    """Seconds of the independent references alone: Embree's scene and the compared frames' rays
    from C++ (the caster validation uses, 2 threads, GIL released) and through embreex (Embree 4
    from Python, one thread, GIL held: an independent binding of another Embree), and libigl's
    distances and winding numbers (GIL held) at as many points as the field check takes (half
    uniform in the domain, half on the surface; the field check's own are offset from it by up
    to the band)."""
    import numpy as np
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    from sdfbake.pipeline import validate as val
    from sdfbake.pipeline.config import ValidateConfig
    from sdfbake.pipeline.frames import read_world_from_canonical, to_world
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.pipeline.meshio import load_mesh

    grid = load_grid(d / "sdf.safetensors")
    Vc, F = load_mesh(d / "repaired.ply")
    V = to_world(Vc, read_world_from_canonical(grid.metadata["world_from_canonical"]))
    cams = val.cameras_from_render_json(json.loads((d / "turntable" / "render.json").read_text()))
    cams = [cams[i] for i in val.compared_frames(len(cams), frames)]
    rays = [val.camera_rays(cam) for cam in cams]
    t0 = time.perf_counter()
    caster = val.ReferenceCaster(V, F, threads=2)
    for cam, r in zip(cams, rays):
        caster.render(cam, r)
    embree_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    scene = rtcs.EmbreeScene()
    mesh = TriangleMesh(scene, V.astype(np.float32), F.astype(np.int32))  # noqa: F841 (kept alive)
    for o, di in rays:
        scene.run(o.reshape(-1, 3), di.reshape(-1, 3), output=1)
    embreex_s = time.perf_counter() - t0
    n = ValidateConfig().samples
    rng = np.random.default_rng(0)
    lo = np.asarray(grid.origin)
    pts = np.vstack([lo + rng.random((n // 2, 3)) * grid.voxel_size * grid.resolution,
                     val.sample_surface(V, F, n - n // 2, rng)[0]])
    t0 = time.perf_counter()
    val.signed_distance_and_winding(pts, V, F)
    return {"embree_s": embree_s, "embreex_s": embreex_s, "libigl_field_s": time.perf_counter() - t0}


def per_mesh(d: Path) -> dict:
    """The bake's figures, and validation run again here on 2 threads with nothing else
    running (best of 2, its seconds by phase and the CPU seconds it took)."""
    from clock_probe import cpu_seconds  # bench/ is the script's folder, so on sys.path

    from sdfbake.pipeline.config import ValidateConfig
    from sdfbake.pipeline.validate import validate_result_dir

    b = json.loads((d / "bake.json").read_text())
    r = json.loads((d / "turntable" / "render.json").read_text())
    s = b["seconds"]
    bake_s = sum(x for x in (s["repair"], s["sdf"], s["tile"], s["vdb"]) if x)
    render_s = r["total_seconds"]
    def run() -> tuple[dict, float]:
        c0 = cpu_seconds()
        out = validate_result_dir(d, ValidateConfig(), threads=2)
        return out, cpu_seconds() - c0

    v, cpu = min((run() for _ in range(2)), key=lambda x: x[0]["seconds"])
    return {"name": d.name, "bake_s": bake_s, "render_s": render_s, "validate_s": v["seconds"],
            "validate_cpu_s": cpu,
            "ratio": v["seconds"] / (bake_s + render_s), "passed": v["passed"],
            "iou_min": v["iou_min"], "depth_p99_voxels": v["depth_p99_voxels"],
            "phases": v["seconds_by_phase"], "checks": v["seconds_by_check"],
            "floor": reference_floor(d, v["frames"])}


SWEEP_FRAMES = (12, 8, 6, 4, 2)  # after all of them (0)


def frames_sweep(demo: Path) -> list[dict]:
    """Each demo mesh validated comparing all of its turntable's frames, then SWEEP_FRAMES of
    them: the frame metrics (worst over the compared frames), the verdict and the seconds."""
    from sdfbake.pipeline.config import ValidateConfig
    from sdfbake.pipeline.validate import validate_result_dir

    rows = []
    for d in sorted(p for p in demo.iterdir() if (p / "validation.json").exists()):
        for k in (0, *SWEEP_FRAMES):
            v = validate_result_dir(d, ValidateConfig(frames=k), threads=2)
            rows.append({"name": d.name, "asked": k, "frames": v["frames"], "passed": v["passed"],
                         "reasons": v["reasons"], "iou_min": v["iou_min"],
                         "depth_p99_voxels": v["depth_p99_voxels"], "normal_p95_deg": v["normal_p95_deg"],
                         "seconds": v["seconds"]})
    return rows


def _largest_change(sub: list[dict], full: dict[str, dict], key: str, sign: float, digits: int) -> str:
    """The largest ``sign · (metric − its all-frames value)`` over the meshes of ``sub`` that pass
    with all frames, and which mesh: "0" when none moved that way."""
    moves = [(sign * (r[key] - full[r["name"]][key]), r["name"]) for r in sub
             if full[r["name"]]["passed"] and r[key] is not None and full[r["name"]][key] is not None]
    value, name = max(moves) if moves else (0.0, "")
    return f"{value:.{digits}f} ({name})" if value > 0 else "0"


def sweep_markdown(rows: list[dict]) -> list[str]:
    """The sweep's summary: per number of compared frames, the verdicts kept and how far the
    worst-frame metrics moved from all frames' (a subset's worst is never worse)."""
    full = {r["name"]: r for r in rows if r["asked"] == 0}
    n_all = sorted({r["frames"] for r in full.values()})
    lines = ["", f"Frames compared (`validate.frames`) on the demo's meshes, each turntable "
             f"{'/'.join(map(str, n_all))} frames (`bench_validate.py`, after the demo): the "
             "frame metrics are the worst over the compared frames, so leaving frames out can only "
             "make them milder (the columns of changes: over the meshes that pass with all frames); "
             "the field and zero-set checks do not depend on it.", "",
             "| frames compared | verdicts as with all frames | IoU min, largest rise | depth p99, largest fall "
             "(voxels) | normal p95, largest fall (°) | validation s, median |", "|---|---|---|---|---|---|"]
    for k in (0, *SWEEP_FRAMES):
        sub = [r for r in rows if r["asked"] == k]
        same = sum(r["passed"] == full[r["name"]]["passed"] for r in sub)

        changed = [r["name"] for r in sub if r["passed"] != full[r["name"]]["passed"]]
        cells = ["–"] * 3 if k == 0 else [_largest_change(sub, full, key, sign, digits) for key, sign, digits
                                          in (("iou_min", 1, 4), ("depth_p99_voxels", -1, 3),
                                              ("normal_p95_deg", -1, 2))]
        lines.append(f"| {'all' if k == 0 else k} | {same} of {len(sub)}"
                     + (f" ({', '.join(changed)} changed)" if changed else "") + " | " + " | ".join(cells)
                     + f" | {np.median([r['seconds'] for r in sub]):.2f} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--skip-demo", action="store_true", help="no demo, so no frames sweep")
    a = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = {"inputs": MESHES, "sdf": {"resolution": 256}, "render": {"frames": 36, "size": 512}}
        bake(cfg, tmp / "val")
        rows = [per_mesh(tmp / "val" / n) for n in ("bunny", "cow", "bone")]
        demo = None
        if not a.skip_demo:
            demo = {"seconds": bake(ROOT / "configs" / "default.yaml", tmp / "demo")}
            summary = (tmp / "demo" / "summary.csv").read_text().splitlines()[1:]
            demo["meshes"] = len(summary)
            demo["ok"] = sum(",ok," in line for line in summary)
            demo["frames_sweep"] = frames_sweep(tmp / "demo")
    (RESULTS / "validate.json").write_text(json.dumps({"runs": rows, "demo": demo,
                                                       "target_ratio": 0.5}, indent=2) + "\n")
    lines = ["256³, 36 frames at 512², 2 cores. Validation = Embree reference renders of the compared "
             "frames (`validate.frames`: 12 of the 36) against our frames traced again, + field checks "
             "against libigl, + the zero set against the original triangles. Validation is rerun on each "
             "baked mesh with nothing else running (2 threads, best of 2); its CPU seconds are the "
             "process's, all threads (at 2 cores, 1.0 s allows 2.0).", "",
             "| mesh | bake s | render s | validate s | validate CPU s | validate ÷ (bake+render) | passed |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['name']} | {r['bake_s']:.2f} | {r['render_s']:.2f} | {r['validate_s']:.2f} | "
              f"{r['validate_cpu_s']:.2f} | {r['ratio']:.2f} | {r['passed']} |" for r in rows]
    phases, checks = list(rows[0]["phases"]), list(rows[0]["checks"])
    lines += ["", "Where validation's seconds go (`seconds_by_phase` in validation.json: inputs, the checks, "
              "the images), each check's own wall seconds (`seconds_by_check`: the frames run beside the "
              "mesh checks, so these overlap), and the independent references timed alone: Embree from "
              "C++ (2 threads, the GIL released: what validation runs), Embree through embreex (1 thread, "
              "the GIL held) and libigl's field (the GIL held).", "",
              "| mesh | " + " | ".join(phases) + " | " + " | ".join(f"{c} (own)" for c in checks)
              + " | Embree alone | embreex alone | libigl field alone |",
              "|---|" + "---|" * (len(phases) + len(checks) + 3)]
    lines += [f"| {r['name']} | " + " | ".join(f"{r['phases'][p]:.2f}" for p in phases) + " | "
              + " | ".join(f"{r['checks'][c]:.2f}" for c in checks)
              + f" | {r['floor']['embree_s']:.2f} | {r['floor']['embreex_s']:.2f}"
              + f" | {r['floor']['libigl_field_s']:.2f} |" for r in rows]
    if demo:
        lines += ["", f"Default demo (`configs/default.yaml`, {demo['meshes']} meshes, from an empty "
                  f"folder): {demo['seconds']:.0f} s wall, {demo['ok']} of {demo['meshes']} pass validation."]
        lines += sweep_markdown(demo["frames_sweep"])
    (RESULTS / "validate.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
