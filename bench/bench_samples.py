"""Training samples: samples per second per core, and the time they add to a bake.

Repairs and bakes four shipped meshes (pymeshlab's bunny, cow, bone; pyvista's nut) at 256³
with the product's repair, sdf and tile stages, then draws 500k samples of each (the samples
stage's core, ``make_samples``: 450k near the surface over the default sigmas, 50k uniform,
unit_sphere, with gradients), best of --repeats. The distance queries (libigl, one core) and
the winding-number sides (the bake's tree, every core) are also timed alone on the same points.
"Added to a bake" is the samples time over repair + sdf + tile; a bake with samples disabled
runs no samples job at all. Writes bench/results/samples.json and bench/results/samples.md.

    .venv/bin/python bench/bench_samples.py [--samples 500000] [--resolution 256] [--repeats 2]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
MESHES = [("pymeshlab", "tests/sample_meshes/bunny.obj"), ("pymeshlab", "tests/sample_meshes/cow.obj"),
          ("pymeshlab", "tests/sample_meshes/bone.ply"), ("pyvista", "examples/nut.ply")]


def shipped(package: str, rel: str) -> Path:
    spec = importlib.util.find_spec(package)
    return Path(next(iter(spec.submodule_search_locations))) / rel


def bench_mesh(package: str, rel: str, n: int, count: int, repeats: int) -> dict:
    import igl

    from sdfbake.pipeline.config import RepairConfig, SamplesConfig, SdfConfig
    from sdfbake.pipeline.meshio import load_mesh
    from sdfbake.pipeline.repair import repair
    from sdfbake.pipeline.samples import _apply, bake_inside, make_samples
    from sdfbake.pipeline.sdf import compute_sdf
    from sdfbake.pipeline.tile import quantize

    V, F = load_mesh(shipped(package, rel))
    t0 = time.perf_counter()
    Vc, Fc, rep = repair(V, F, RepairConfig(tetwild=False))
    t_repair = time.perf_counter() - t0
    world = np.asarray(rep.world_from_canonical)
    t0 = time.perf_counter()
    quantize(compute_sdf(Vc, Fc, SdfConfig(resolution=n)), 8, world)
    t_bake = time.perf_counter() - t0
    cfg = replace(SamplesConfig(), enabled=True, near=count * 9 // 10, uniform=count - count * 9 // 10,
                  gradients=True)
    best, s = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        s = make_samples(Vc, Fc, world, cfg, seed=[0, 1])
        best = min(best, time.perf_counter() - t0)
    P = _apply(np.linalg.inv(s.normalized_from_world @ world), s.points.astype(np.float64))
    P = np.ascontiguousarray(P)
    tree = igl.AABB()
    tree.init(Vc, Fc)
    t0 = time.perf_counter()
    tree.squared_distance(Vc, Fc, P)
    t_dist = time.perf_counter() - t0
    t0 = time.perf_counter()
    bake_inside(Vc, Fc, P)
    t_sign = time.perf_counter() - t0
    cores = len(os.sched_getaffinity(0))
    return {"mesh": Path(rel).stem, "faces": int(len(Fc)), "samples": len(s.points),
            "seconds": best, "samples_per_s": len(s.points) / best,
            "samples_per_s_per_core": len(s.points) / best / cores,
            "distance_s": t_dist, "sign_s": t_sign, "repair_s": t_repair, "bake_s": t_bake,
            "added_to_bake": best / (t_repair + t_bake)}


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# Training samples (`bench/bench_samples.py`)",
        "",
        f"`{result['command']}` — {m['cores']} cores ({m['cpu']}), {result['samples']} samples a "
        f"mesh (90 % near the surface over σ = 0.0025 and 0.00025 of the bounding sphere, 10 % "
        f"uniform; unit_sphere, gradients), bake at {result['resolution']}³, best of "
        f"{result['repeats']}.",
        "",
        "| mesh | faces | samples/s | per core | distances (1 core) | sides (all cores) | "
        "samples stage | repair + sdf + tile | added to the bake |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["runs"]:
        lines.append(
            f"| {r['mesh']} | {r['faces']} | {r['samples_per_s'] / 1e3:.1f} k | "
            f"{r['samples_per_s_per_core'] / 1e3:.1f} k | {r['distance_s']:.2f} s | "
            f"{r['sign_s']:.2f} s | {r['seconds']:.2f} s | {r['repair_s'] + r['bake_s']:.2f} s | "
            f"{100 * r['added_to_bake']:.0f} % |")
    lines += [
        "",
        "The sides (the bake's winding-number tree at β = 3, refined near ½) are most of the "
        "time: near-surface points open many tree nodes. With `samples.enabled: false` (the "
        "default) no samples job exists and a bake takes no longer.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--samples", type=int, default=500_000)
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    runs = []
    for package, rel in MESHES:
        r = bench_mesh(package, rel, args.resolution, args.samples, args.repeats)
        print(json.dumps(r))
        runs.append(r)
    command = (f"python bench/bench_samples.py --samples {args.samples} --resolution "
               f"{args.resolution} --repeats {args.repeats}")
    result = {"command": command, "samples": args.samples, "resolution": args.resolution,
              "repeats": args.repeats, "runs": runs,
              "machine": {"cpu": platform.processor() or platform.machine(),
                          "cores": len(os.sched_getaffinity(0))}}
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "samples.json").write_text(json.dumps(result, indent=1) + "\n")
    (HERE / "results" / "samples.md").write_text(markdown(result))


if __name__ == "__main__":
    main()
