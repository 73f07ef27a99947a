"""Render benchmark: frustum vs per-pixel sphere tracing of the bunny, and Embree as the anchor.

Bakes pymeshlab's bunny at 256³ and 512³ once (cached under bench/results/tmp/), renders 512²
and 1024² views and a 36-frame turntable, and writes bench/results/render.json:
distance queries per pixel (frustum levels, pixel level, total), wall time, Mrays/s per core,
seconds per turntable, and Embree's ray cast of the repaired mesh for the same camera.

    .venv/bin/python bench/bench_render.py [--resolutions 256 512] [--sizes 512 1024] [--quick]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import os
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
TMP = HERE / "results" / "tmp"
log = logging.getLogger("bench_render")


def bunny_path() -> Path:
    spec = importlib.util.find_spec("pymeshlab")
    return Path(next(iter(spec.submodule_search_locations))) / "tests" / "sample_meshes" / "bunny.obj"


def repaired_bunny() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V canonical, F, world_from_canonical) of the repaired bunny (cached)."""
    from sdfbake.pipeline.config import RepairConfig
    from sdfbake.pipeline.meshio import load_mesh
    from sdfbake.pipeline.repair import repair

    cache = TMP / "bunny_repaired.npz"
    if cache.exists():
        z = np.load(cache)
        return z["V"], z["F"], z["M"]
    V, F = load_mesh(bunny_path())
    V2, F2, rep = repair(V, F, RepairConfig(tetwild=False))
    M = np.asarray(rep.world_from_canonical, np.float64)
    TMP.mkdir(parents=True, exist_ok=True)
    np.savez(cache, V=V2, F=F2, M=M)
    return V2, F2, M


def bunny_grid(n: int, bits: int = 8):
    """The bunny baked at resolution n (cached safetensors grid)."""
    from sdfbake import load_grid
    from sdfbake.pipeline.config import SdfConfig
    from sdfbake.pipeline.sdf import compute_sdf
    from sdfbake.pipeline.tile import quantize, write_grid

    path = TMP / f"bunny_{n}_{bits}.safetensors"
    if not path.exists():
        V, F, M = repaired_bunny()
        t0 = time.perf_counter()
        sparse = compute_sdf(V, F, SdfConfig(resolution=n))
        tensors, meta, _ = quantize(sparse, bits, M)
        write_grid(path, tensors, meta)
        log.info("baked bunny %d³ in %.1f s", n, time.perf_counter() - t0)
    return load_grid(path)


def embree_anchor(cam, V: np.ndarray, F: np.ndarray, M: np.ndarray, repeats: int = 3) -> dict:
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    Vw = (np.c_[V, np.ones(len(V))] @ M.T)[:, :3]
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, Vw[F].astype(np.float32))
    o, d = cam.rays()
    o = o.reshape(-1, 3).astype(np.float32)
    d = d.reshape(-1, 3).astype(np.float32)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = scene.run(o, d, output=1)
        best = min(best, time.perf_counter() - t0)
    hit = res["geomID"].reshape(cam.height, cam.width) >= 0
    t = np.where(hit, res["tfar"].reshape(cam.height, cam.width), np.inf)
    return {"seconds": best, "mrays_per_s": o.shape[0] / best / 1e6, "hit": hit, "depth": t}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolutions", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--frames", type=int, default=36)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", default=str(HERE / "results" / "render.json"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from sdfbake.pipeline.atomic import write_json
    from sdfbake.renderer.camera import turntable
    from sdfbake.renderer.turntable import render, stored_bounds

    cores = args.threads or os.cpu_count() or 1
    V, F, M = repaired_bunny()
    results = {"cores": cores, "cases": [], "turntables": []}
    for n in args.resolutions:
        grid = bunny_grid(n)
        lo, hi = stored_bounds(grid)
        center, radius = 0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo))
        for size in args.sizes:
            cam = turntable(center, radius, 8, 20.0, 35.0, size)[1]
            anchor = embree_anchor(cam, V, F, M)
            case = {"resolution": n, "size": size, "embree": {k: anchor[k] for k in ("seconds", "mrays_per_s")}}
            for mode in ("frustum", "pixel"):
                render(grid, cam, mode=mode, threads=args.threads)  # warm up (page in the mmap)
                runs = [render(grid, cam, mode=mode, threads=args.threads) for _ in range(3)]
                r = min(runs, key=lambda x: x.stats["wall_s"])
                s = {k: v for k, v in r.stats.items() if k != "histogram"}
                s["mrays_per_s_per_core"] = s["mrays_per_s"] / cores
                both = (r.mask == 1) & anchor["hit"]
                s["mask_agreement_vs_embree"] = float(((r.mask == 1) == anchor["hit"]).mean())
                s["depth_p99_voxels_vs_embree"] = float(
                    np.percentile(np.abs(r.depth[both] - anchor["depth"][both]), 99) / grid.voxel_size
                ) if both.any() else None
                case[mode] = s
                log.info("%d³ %d² %-7s: %.2f frustum + %.2f pixel = %.2f queries/px, %.1f ms, "
                         "%.1f Mrays/s/core (embree %.1f Mrays/s)", n, size, mode,
                         s["frustum_queries_per_pixel"], s["pixel_queries_per_pixel"],
                         s["total_queries_per_pixel"], 1e3 * s["wall_s"], s["mrays_per_s_per_core"],
                         anchor["mrays_per_s"])
            case["query_reduction"] = case["pixel"]["total_queries_per_pixel"] / case["frustum"]["total_queries_per_pixel"]
            case["speedup_vs_pixel"] = case["pixel"]["wall_s"] / case["frustum"]["wall_s"]
            case["speedup_vs_embree"] = anchor["seconds"] / case["frustum"]["wall_s"]
            results["cases"].append(case)
        for mode in ("frustum", "pixel"):
            cams = turntable(center, radius, args.frames, 20.0, 35.0, 512)
            t0 = time.perf_counter()
            stats = [render(grid, c, mode=mode, threads=args.threads).stats for c in cams]
            results["turntables"].append({
                "resolution": n, "size": 512, "frames": args.frames, "mode": mode,
                "seconds": time.perf_counter() - t0,
                "trace_seconds": sum(s["wall_s"] for s in stats),
                "pixel_queries_per_pixel": float(np.mean([s["pixel_queries_per_pixel"] for s in stats])),
                "total_queries_per_pixel": float(np.mean([s["total_queries_per_pixel"] for s in stats])),
            })
            log.info("turntable %d³ %s: %.2f s", n, mode, results["turntables"][-1]["seconds"])
    results["targets"] = {"pixel_queries_per_pixel_max": 3.0, "query_reduction_min": 4.0,
                          "mrays_per_s_per_core_min_at_1024": 10.0, "faster_than_embree": True}
    write_json(args.out, results)
    print(json.dumps(results["cases"], indent=1, default=float)[:4000])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
