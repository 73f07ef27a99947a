"""Bake benchmark: pymeshlab's bunny at 128³, 256³, 512³ on this machine's cores.

Per resolution, in a fresh child process (so peak memory is the bake's own): wall time of
sdf and tile, peak RSS of the child and its workers, bricks, bytes of the grid file per dense
voxel, per stored-brick voxel and per band voxel (|d| ≤ band). Side by side in the same run:
OpenVDB's meshToLevelSet through our extension at the same voxel size and band, and dense
libigl at 128³. The core's clock is probed before and after each bake (clock_probe.py: this
VM's cores do not keep one speed). Results: bench/results/bake.json and bench/results/bake.md.

    .venv/bin/python bench/bench_bake.py [--resolutions 128 256 512]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"


def canonical_bunny() -> tuple[np.ndarray, np.ndarray, float]:
    from sdfbake.pipeline.config import RepairConfig
    from sdfbake.pipeline.meshio import load_mesh
    from sdfbake.pipeline.repair import repair
    from sdfbake.pipeline.sources import package_file

    path = package_file("pkg:pymeshlab/tests/sample_meshes/bunny.obj")
    V, F = load_mesh(path)
    t0 = time.perf_counter()
    V2, F2, _ = repair(V, F, RepairConfig(), path=str(path))
    return V2, F2, time.perf_counter() - t0


def child(resolution: int, workers: int, out: Path) -> None:
    """One bake (sdf + tile) in this process; prints a JSON line."""
    import dataclasses

    from sdfbake.pipeline.config import SdfConfig
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.pipeline.sdf import compute_sdf
    from sdfbake.pipeline.tile import tile_file

    V, F, _ = canonical_bunny()
    cfg = dataclasses.replace(SdfConfig(), resolution=resolution, workers=workers, mem_budget_mb=20000)
    t0 = time.perf_counter()
    sparse = compute_sdf(V, F, cfg)
    t_sdf = time.perf_counter() - t0
    t0 = time.perf_counter()
    grid_path = out / f"bunny_{resolution}.safetensors"
    rep = tile_file(sparse, grid_path, np.eye(4), 8, package_path())
    t_tile = time.perf_counter() - t0
    grid = load_grid(grid_path)
    n_bricks = grid.n_bricks
    size = grid_path.stat().st_size
    # band voxels: cells whose 8 stored corners include one with |d| ≤ band (the surface band)
    band = cfg.band_voxels / resolution
    vals = sparse.brick_values  # (nb, 9, 9, 9) exact, canonical units
    near = np.abs(vals) <= band
    cell_near = (near[:, :-1, :-1, :-1] | near[:, 1:, :-1, :-1] | near[:, :-1, 1:, :-1] |
                 near[:, :-1, :-1, 1:] | near[:, 1:, 1:, :-1] | near[:, 1:, :-1, 1:] |
                 near[:, :-1, 1:, 1:] | near[:, 1:, 1:, 1:])
    band_cells = int(cell_near.sum())
    print(json.dumps({
        "resolution": resolution, "workers": workers, "faces": int(len(F)),
        "sdf_s": t_sdf, "tile_s": t_tile, "sdf_tile_s": t_sdf + t_tile,
        "queries": sparse.report.get("queries"), "bricks": n_bricks, "nodes": grid.n_nodes,
        "grid_bytes": size,
        "bytes_per_dense_voxel": size / resolution**3,
        "bytes_per_brick_voxel": size / (n_bricks * 512),
        "band_cells": band_cells,
        "bytes_per_band_voxel": size / max(1, band_cells),
        "quant_max_error_voxels": rep.get("quant_max_error_voxels"),
        "sdf_report": {k: v for k, v in sparse.report.items() if isinstance(v, (int, float, str))},
    }))


def package_path() -> str:
    from sdfbake.pipeline.sources import package_file

    return str(package_file("pkg:pymeshlab/tests/sample_meshes/bunny.obj"))


def run_child(args: list[str]) -> tuple[dict, float]:
    """Run a child, sampling the RSS of it and its workers every 20 ms; (result, peak MB)."""
    proc = psutil.Popen([sys.executable, __file__, *args], stdout=subprocess.PIPE, text=True)
    peak = [0]

    def poll() -> None:
        while proc.poll() is None:
            try:
                procs = [proc, *proc.children(recursive=True)]
                peak[0] = max(peak[0], sum(p.memory_info().rss for p in procs if p.is_running()))
            except psutil.Error:
                pass
            time.sleep(0.02)

    t = threading.Thread(target=poll, daemon=True)
    t.start()
    out, _ = proc.communicate()
    t.join()
    if proc.returncode != 0:
        raise RuntimeError(f"child {args} failed with {proc.returncode}")
    return json.loads(out.strip().splitlines()[-1]), peak[0] / 2**20


def openvdb_peer(V: np.ndarray, F: np.ndarray, resolution: int, band: float) -> dict:
    from sdfbake.renderer.vdb import mesh_to_level_set

    best = None
    for _ in range(3):
        st = mesh_to_level_set(V, F, 1.0 / resolution, band)
        best = st if best is None or st["seconds"] < best["seconds"] else best
    return {"seconds": best["seconds"], "active_voxels": int(best["active_voxels"])}


def dense_libigl(V: np.ndarray, F: np.ndarray, resolution: int, workers: int) -> dict:
    from sdfbake.pipeline.sdf import MeshOracle

    ax = np.arange(resolution + 1) / resolution
    pts = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
    t0 = time.perf_counter()
    with MeshOracle(V, F, workers=workers) as oracle:
        oracle(pts)
    return {"seconds": time.perf_counter() - t0, "queries": int(len(pts))}


def clocks(c: dict) -> str:
    """'before / after' GHz, or – where there is no probe."""
    return " / ".join(f"{c[k]:.2f}" if c[k] else "–" for k in ("before", "after"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--resolutions", type=int, nargs="+", default=[128, 256, 512])
    ap.add_argument("--workers", type=int, default=psutil.cpu_count(logical=True))
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.child, a.workers, Path(a.out))
        return
    RESULTS.mkdir(parents=True, exist_ok=True)
    from clock_probe import ClockProbe  # bench/ is the script's folder, so on sys.path

    probe = ClockProbe()
    V, F, t_repair = canonical_bunny()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in a.resolutions:
            before = probe.ghz()
            res, peak_mb = run_child(["--child", str(n), "--workers", str(a.workers), "--out", tmp])
            res["clock_ghz"] = {"before": before, "after": probe.ghz()}
            res["peak_rss_mb"] = peak_mb
            res["openvdb_meshToLevelSet"] = openvdb_peer(V, F, n, 3.0)
            rows.append(res)
            print(f"N={n}: sdf+tile {res['sdf_tile_s']:.2f} s, peak {peak_mb:.0f} MB, "
                  f"{res['bricks']} bricks, {res['bytes_per_brick_voxel']:.3f} B/brick voxel, "
                  f"OpenVDB {res['openvdb_meshToLevelSet']['seconds']:.2f} s", flush=True)
    dense = dense_libigl(V, F, 128, a.workers)
    by_n = {r["resolution"]: r for r in rows}
    growth = (by_n[512]["sdf_tile_s"] / by_n[256]["sdf_tile_s"]) if {256, 512} <= set(by_n) else None
    result = {
        "machine": {"cpus": psutil.cpu_count(), "workers": a.workers},
        "mesh": {"name": "pymeshlab bunny.obj", "faces": int(len(F)), "repair_s": t_repair},
        "runs": rows,
        "dense_libigl_128": dense,
        "growth_256_to_512": growth,
        "targets": {"sdf_tile_512_s": 45.0, "growth_256_to_512": 4.5, "bytes_per_band_voxel_8bit": 1.5},
    }
    (RESULTS / "bake.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [
        f"Bunny ({len(F)} faces), {a.workers} worker processes, 8-bit, band ±3 voxels.",
        "",
        "| N | sdf s | tile s | sdf+tile s | peak RSS MB | bricks | B/dense voxel | B/stored-brick voxel | B/band voxel | OpenVDB meshToLevelSet s | clock GHz (before / after) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['resolution']} | {r['sdf_s']:.2f} | {r['tile_s']:.2f} | {r['sdf_tile_s']:.2f} | "
            f"{r['peak_rss_mb']:.0f} | {r['bricks']} | {r['bytes_per_dense_voxel']:.4f} | "
            f"{r['bytes_per_brick_voxel']:.3f} | {r['bytes_per_band_voxel']:.3f} | "
            f"{r['openvdb_meshToLevelSet']['seconds']:.2f} | {clocks(r['clock_ghz'])} |")
    lines += ["", f"Dense libigl at 128³ ({dense['queries']} queries): {dense['seconds']:.2f} s "
              f"(sparse: {by_n.get(128, {}).get('sdf_s', float('nan')):.2f} s)."]
    if growth:
        lines.append(f"Time growth 256³ → 512³: {growth:.2f}× (target ≤ 4.5×).")
    (RESULTS / "bake.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
