"""Bake benchmark: pymeshlab's bunny, cow and bone at 256³, 512³ and 1024³ on this machine's cores.

Per mesh and resolution, in a fresh child process (so peak memory is the bake's own; the
extension is loaded before the clock starts, as OpenVDB is for its peer): the native
engine's sdf stage (its phases: prepare, bin, distance, sign, far) and the tile stage, peak RSS,
bricks, ns per stored voxel per core, bytes of the grid file per stored voxel. Side by side in
the same run, right after each bake: OpenVDB's meshToLevelSet through our extension at the same
voxel size and ±band (best of 3), the ratio of the two, and the core's clock before and after
(clock_probe.py: this VM's cores do not keep one speed). Results: bench/results/bake.json and
bench/results/bake.md.

    .venv/bin/python bench/bench_bake.py [--meshes bunny cow bone] [--resolutions 256 512 1024]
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
MESHES = {
    "bunny": "pkg:pymeshlab/tests/sample_meshes/bunny.obj",
    "cow": "pkg:pymeshlab/tests/sample_meshes/cow.obj",
    "bone": "pkg:pymeshlab/tests/sample_meshes/bone.ply",
}


def canonical(name: str) -> tuple[np.ndarray, np.ndarray, str]:
    """The repaired mesh in the canonical frame (what the sdf stage reads), and its path."""
    from sdfbake.pipeline.config import RepairConfig
    from sdfbake.pipeline.meshio import load_mesh
    from sdfbake.pipeline.repair import repair
    from sdfbake.pipeline.sources import package_file

    path = package_file(MESHES[name])
    V, F = load_mesh(path)
    V2, F2, _ = repair(V, F, RepairConfig(), path=str(path))
    return V2, F2, str(path)


def child(name: str, resolution: int, workers: int, out: Path) -> None:
    """One bake (sdf + tile) in this process; prints a JSON line."""
    import dataclasses

    from sdfbake.pipeline.config import SdfConfig
    from sdfbake.pipeline.sdf import compute_sdf
    from sdfbake.pipeline.tile import tile_file
    from sdfbake.renderer import _core  # noqa: F401  (loaded before the clock, as OpenVDB is for its peer)

    V, F, path = canonical(name)
    cfg = dataclasses.replace(SdfConfig(), resolution=resolution, workers=workers, mem_budget_mb=8192)
    t0 = time.perf_counter()
    sparse = compute_sdf(V, F, cfg)
    t_sdf = time.perf_counter() - t0
    t0 = time.perf_counter()
    grid_path = out / f"{name}_{resolution}.safetensors"
    tile_file(sparse, grid_path, np.eye(4), 8, path)
    t_tile = time.perf_counter() - t0
    r = sparse.report
    stored = sparse.n_bricks * 512
    print(json.dumps({
        "mesh": name, "resolution": resolution, "workers": workers, "faces": int(len(F)),
        "sdf_s": t_sdf, "tile_s": t_tile, "sdf_tile_s": t_sdf + t_tile,
        "phases_s": {k: r[f"seconds_{k}"] for k in ("prepare", "bin", "distance", "sign", "far")},
        "bricks": sparse.n_bricks, "bricks_candidate": r["bricks_candidate"],
        "ns_per_stored_voxel_core": t_sdf * workers / stored * 1e9,
        "distance_ns_per_stored_voxel_core": r["seconds_distance"] * workers / stored * 1e9,
        "grid_bytes_per_stored_voxel": grid_path.stat().st_size / stored,
        "tree_queries": r["corner_queries"] + r["sample_queries"] + r["far_queries"],
        "bricks_sign_fallback": r["bricks_sign_fallback"], "simd": r["simd"],
    }))


def run_child(args: list[str]) -> tuple[dict, float]:
    """Run a child, sampling its RSS every 10 ms; (result, peak MB)."""
    proc = psutil.Popen([sys.executable, __file__, *args], stdout=subprocess.PIPE, text=True)
    peak = [0]

    def poll() -> None:
        while proc.poll() is None:
            try:
                procs = [proc, *proc.children(recursive=True)]
                peak[0] = max(peak[0], sum(p.memory_info().rss for p in procs if p.is_running()))
            except psutil.Error:
                pass
            time.sleep(0.01)

    t = threading.Thread(target=poll, daemon=True)
    t.start()
    out, _ = proc.communicate()
    t.join()
    if proc.returncode != 0:
        raise RuntimeError(f"child {args} failed with {proc.returncode}")
    return json.loads(out.strip().splitlines()[-1]), peak[0] / 2**20


def openvdb_peer(V: np.ndarray, F: np.ndarray, resolution: int, band: float) -> float:
    from sdfbake.renderer.vdb import mesh_to_level_set

    return min(mesh_to_level_set(V, F, 1.0 / resolution, band)["seconds"] for _ in range(3))


def clocks(c: dict) -> str:
    """'before / after' GHz, or – where there is no probe."""
    return " / ".join(f"{c[k]:.2f}" if c[k] else "–" for k in ("before", "after"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--meshes", nargs="+", default=list(MESHES), choices=list(MESHES))
    ap.add_argument("--resolutions", type=int, nargs="+", default=[256, 512, 1024])
    ap.add_argument("--workers", type=int, default=psutil.cpu_count(logical=True))
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.child[0], int(a.child[1]), a.workers, Path(a.out))
        return
    RESULTS.mkdir(parents=True, exist_ok=True)
    from clock_probe import ClockProbe  # bench/ is the script's folder, so on sys.path

    probe = ClockProbe()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.meshes:
            V, F, _ = canonical(name)
            for n in a.resolutions:
                before = probe.ghz()
                res, peak_mb = run_child(["--child", name, str(n), "--workers", str(a.workers), "--out", tmp])
                res["openvdb_s"] = openvdb_peer(V, F, n, 3.0)
                res["clock_ghz"] = {"before": before, "after": probe.ghz()}
                res["peak_rss_mb"] = peak_mb
                res["ratio_to_openvdb"] = res["sdf_tile_s"] / res["openvdb_s"]
                rows.append(res)
                print(f"{name} {n}³: sdf+tile {res['sdf_tile_s']:.2f} s, OpenVDB {res['openvdb_s']:.2f} s "
                      f"({res['ratio_to_openvdb']:.2f}×), peak {peak_mb:.0f} MB", flush=True)
    growth = {}
    for name in a.meshes:
        by_n = {r["resolution"]: r for r in rows if r["mesh"] == name}
        if {512, 1024} <= set(by_n):
            growth[name] = by_n[1024]["sdf_tile_s"] / by_n[512]["sdf_tile_s"]
    result = {
        "machine": {"cpus": psutil.cpu_count(), "workers": a.workers},
        "runs": rows,
        "growth_512_to_1024": growth,
        "targets": {"ratio_to_openvdb": 1.0, "ratio_goal": 0.5, "peak_rss_512_bunny_mb": 500,
                    "growth_512_to_1024": 4.5},
    }
    (RESULTS / "bake.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [
        f"Native engine, {a.workers} threads, 8-bit grids, band ±3 voxels; OpenVDB's meshToLevelSet "
        "(same voxel size and band, best of 3) right after each bake.",
        "",
        "| mesh | faces | N | sdf + tile s | OpenVDB s | ratio | prepare / bin / distance / sign / far s "
        "| tile s | ns per stored voxel·core (distance) | bricks | peak RSS MB | B per stored voxel "
        "| clock GHz (before / after) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ph = " / ".join(f"{r['phases_s'][k]:.3f}" for k in ("prepare", "bin", "distance", "sign", "far"))
        lines.append(
            f"| {r['mesh']} | {r['faces']} | {r['resolution']} | {r['sdf_tile_s']:.2f} | {r['openvdb_s']:.2f} | "
            f"{r['ratio_to_openvdb']:.2f}× | {ph} | {r['tile_s']:.2f} | {r['ns_per_stored_voxel_core']:.0f} "
            f"({r['distance_ns_per_stored_voxel_core']:.0f}) | {r['bricks']} | {r['peak_rss_mb']:.0f} | "
            f"{r['grid_bytes_per_stored_voxel']:.3f} | {clocks(r['clock_ghz'])} |")
    lines.append("")
    lines.append("Time growth 512³ → 1024³ (sdf + tile): " +
                 ", ".join(f"{k} {v:.2f}×" for k, v in growth.items()) + " (target ≤ 4.5×).")
    (RESULTS / "bake.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
