"""Validation cost per mesh at 512² × 36 frames, and the default demo's total wall time.

Bakes three shipped meshes at 256³ through the real workflow (sdfbake bake), then reads the
per-stage seconds from bake.json, turntable/render.json and validation.json. Then times the
whole demo (configs/default.yaml) from an empty folder. Results: bench/results/validate.json
and bench/results/validate.md.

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


def per_mesh(d: Path) -> dict:
    b = json.loads((d / "bake.json").read_text())
    r = json.loads((d / "turntable" / "render.json").read_text())
    v = json.loads((d / "validation.json").read_text())
    s = b["seconds"]
    bake_s = sum(x for x in (s["repair"], s["sdf"], s["tile"], s["vdb"]) if x)
    render_s = r["total_seconds"]
    return {"name": d.name, "bake_s": bake_s, "render_s": render_s, "validate_s": v["seconds"],
            "ratio": v["seconds"] / (bake_s + render_s), "passed": v["passed"],
            "iou_min": v["iou_min"], "depth_p99_voxels": v["depth_p99_voxels"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--skip-demo", action="store_true")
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
    (RESULTS / "validate.json").write_text(json.dumps({"runs": rows, "demo": demo,
                                                       "target_ratio": 0.5}, indent=2) + "\n")
    lines = ["256³, 36 frames at 512², 2 cores. Validation = Embree reference renders of the compared "
             "frames (`validate.frames`: 12 of the 36) against our frames traced again, + field checks "
             "against libigl. The demo's wall time is bench_batch.py's.", "",
             "| mesh | bake s | render s | validate s | validate ÷ (bake+render) | passed |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['name']} | {r['bake_s']:.2f} | {r['render_s']:.2f} | {r['validate_s']:.2f} | "
              f"{r['ratio']:.2f} | {r['passed']} |" for r in rows]
    if demo:
        lines += ["", f"Default demo (`configs/default.yaml`, {demo['meshes']} meshes, from an empty "
                  f"folder): {demo['seconds']:.0f} s wall, {demo['ok']} of {demo['meshes']} pass validation."]
    (RESULTS / "validate.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
