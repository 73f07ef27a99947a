"""Render benchmark: frustum vs per-pixel vs plain sphere tracing of the bunny, Embree as anchor.

Bakes pymeshlab's bunny at 256³ and 512³ once (cached under bench/results/cache/), renders 512²
and 1024² views (threads 1 and 2) and a 36-frame turntable per mode, and writes
bench/results/render.json and bench/results/render.md: distance queries per pixel (frustum
levels, pixel level, total), time (best of --repeats (20) after a warm-up; "call" = the Python call
from argument checks to returned arrays, "wall" = the tracer's own clock), Mrays/s per core
(rays = W·H primary rays, from the call time, divided by the thread count), seconds per
turntable, and Embree's ray cast of the repaired mesh for the same camera rays (scene.run only,
without numpy's ray generation; one thread, and two threads on two halves of the rays, since
embreex releases the GIL). Embree and the tracer are timed in alternating rounds, so a slow
spell of the machine hits both, and each round starts with a probe of the core's clock
(clock_probe.py, on the main thread's core): every configuration reports the clock of its best
round beside its rays/s, and rays per clock cycle, which does not move with the machine's
speed. OpenBLAS is held to one thread (its idle workers would share the cores).

Modes: "frustum" (recursive frustum tracing, per-pixel below), "pixel" (per-pixel tracing with
region-exit jumps and the brick map), "sphere" (plain per-pixel sphere tracing: steps of the
sampled clearance only — the baseline of the query-reduction target).

    .venv/bin/python bench/bench_render.py [--resolutions 256 512] [--sizes 512 1024]
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: no spinning BLAS workers

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
TMP = HERE / "results" / "cache"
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


def use_extension(path: str) -> None:
    """Import another build's `_core*.so` in place of the installed extension (A/B of builds);
    call before anything imports sdfbake.renderer."""
    spec = importlib.util.spec_from_file_location("sdfbake.renderer._core", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    sys.modules["sdfbake.renderer._core"] = mod


def turntable_views(grid, frames: int, size: int) -> list:
    """A turntable around the grid's stored bounds: 20° elevation, 35° field of view, size²."""
    from sdfbake.renderer.camera import orbit
    from sdfbake.renderer.turntable import stored_bounds

    lo, hi = stored_bounds(grid)
    return orbit(0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo)), frames, 20.0, 35.0, size)


def bench_camera(grid, size: int):
    """The benchmark's view of a grid: frame 1 of an 8-frame turntable_views."""
    return turntable_views(grid, 8, size)[1]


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
        sparse = compute_sdf(V, F, SdfConfig(resolution=n, workers=2))
        tensors, meta, _ = quantize(sparse, bits, M)
        write_grid(path, tensors, meta)
        log.info("baked bunny %d³ in %.1f s", n, time.perf_counter() - t0)
    return load_grid(path)


class EmbreeAnchor:
    """embreex ray cast of the repaired mesh for one camera's rays (scene built and committed on
    the first run, outside the timings)."""

    def __init__(self, cam, V: np.ndarray, F: np.ndarray, M: np.ndarray):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        Vw = (np.c_[V, np.ones(len(V))] @ M.T)[:, :3]
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, Vw[F].astype(np.float32))
        t0 = time.perf_counter()
        o, d = cam.rays()
        self.raygen_seconds = time.perf_counter() - t0
        self.o = o.reshape(-1, 3).astype(np.float32)
        self.d = d.reshape(-1, 3).astype(np.float32)
        res = self.scene.run(self.o, self.d, output=1)  # builds the BVH
        self.hit = res["geomID"].reshape(cam.height, cam.width) >= 0
        self.depth = np.where(self.hit, res["tfar"].reshape(cam.height, cam.width), np.inf)
        half = len(self.o) // 2
        self.halves = [slice(0, half), slice(half, None)]
        self.pool = ThreadPoolExecutor(2)
        self.best = {1: np.inf, 2: np.inf}
        self.rounds: dict[int, list[float]] = {1: [], 2: []}  # every round's time

    def time(self) -> None:
        t0 = time.perf_counter()
        self.scene.run(self.o, self.d, output=1)
        self.rounds[1].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        list(self.pool.map(lambda s: self.scene.run(self.o[s], self.d[s], output=1), self.halves))
        self.rounds[2].append(time.perf_counter() - t0)
        for th in (1, 2):
            self.best[th] = min(self.best[th], self.rounds[th][-1])


MODES = ("frustum", "pixel", "sphere")


class Best:
    """Best of several renders of one configuration: keeps the fastest call's stats (and its
    images only for the accuracy comparison), so earlier results do not pin memory."""

    def __init__(self, grid, cam, **kw):
        from sdfbake.renderer.turntable import render

        self.render, self.grid, self.cam, self.kw = render, grid, cam, kw
        r = render(grid, cam, **kw)  # warm up: page in the mmap, build the brick map and tables
        self.stats, self.mask, self.depth, self.call_s = r.stats, r.mask, r.depth, np.inf
        self.calls: list[float] = []  # every round's call time
        del r

    def time(self) -> None:
        t0 = time.perf_counter()
        r = self.render(self.grid, self.cam, **self.kw)
        call = time.perf_counter() - t0
        self.calls.append(call)
        if call < self.call_s:
            self.call_s, self.stats = call, dict(r.stats, call_s=call)
        del r


def clock_at_best(clocks: list, times: list[float]) -> float | None:
    """The probed clock (GHz) of the round in which `times` was best (None: no probe)."""
    return clocks[int(np.argmin(times))] if times and clocks and clocks[0] is not None else None


def clock_range(clocks: list) -> dict | None:
    """Least, median and greatest probed clock over a case's rounds (None: no probe)."""
    if not clocks or clocks[0] is None:
        return None
    c = np.array(clocks)
    return {"min": float(c.min()), "median": float(np.median(c)), "max": float(c.max())}


def _ghz(x: float | None) -> str:
    return f"{x:.2f}" if x else "–"


def _table(header: list[str], body: list[list]) -> list[str]:
    """A markdown table, preceded by a blank line."""
    return ["", "| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(str(x) for x in row) + " |" for row in body)]


def median_ratio(case: dict, mode: str, th: str) -> str:
    """Embree ÷ ours, median over the rounds (frustum mode only)."""
    ratio = case.get("speedup_vs_embree_median_of_rounds", {}).get(th)
    return f"{ratio:.2f}×" if mode == "frustum" and ratio is not None else "–"


def markdown(results: dict) -> str:
    body = []
    for c in results["cases"]:
        sphere_q = c["modes"]["sphere"]["1"]["total_queries_per_pixel"]
        grid, image = f"{c['resolution']}³", f"{c['size']}²"
        for mode in MODES:
            for th, s in c["modes"][mode].items():
                emb = c["embree"]["seconds_by_threads"].get(th)
                body.append([grid, image, mode, th, f"{s['frustum_queries_per_pixel']:.2f}",
                             f"{s['pixel_queries_per_pixel']:.2f}", f"{s['total_queries_per_pixel']:.2f}",
                             f"{s['cell_steps_per_pixel']:.2f}", f"{1e3 * s['call_s']:.1f} ({1e3 * s['wall_s']:.1f})",
                             f"{s['mrays_per_s_per_core']:.2f}", _ghz(s.get("clock_ghz_at_best")),
                             _ghz(s.get("mrays_per_gcycle_per_core")), f"{sphere_q / s['total_queries_per_pixel']:.2f}×",
                             f"{emb / s['call_s']:.2f}×" if emb else "–", median_ratio(c, mode, th)])
        e = c["embree"]
        for th, sec in e["seconds_by_threads"].items():
            rate = c["size"] ** 2 / sec / 1e6 / int(th)
            clock = e.get("clock_ghz_at_best") if th == "1" else None  # probed for 1 thread's rounds
            body.append([grid, image, "Embree (mesh)", th, "–", "–", "–", "–",
                         f"{1e3 * sec:.1f} (+{1e3 * e['raygen_seconds']:.0f} numpy ray gen)",
                         f"{rate:.2f}", _ghz(clock), _ghz(rate / clock if clock else None), "–", "1.00×", "1.00×"])
    rows = _table(["grid", "image", "mode", "threads", "frustum q/px", "pixel q/px", "total q/px", "cell steps/px",
                   "call ms (wall)", "Mrays/s/core", "clock GHz (best round)", "M rays per G cycles, per core",
                   "vs sphere (queries)", "vs Embree, same threads (best ÷ best)",
                   "vs Embree (median of per-round ratios)"],
                  body)[1:]
    rows += _table(["grid", "mode", "frames", "size", "seconds (wall, all cores)", "trace seconds", "pixel q/px",
                    "total q/px"],
                   [[f"{t['resolution']}³", t["mode"], t["frames"], f"{t['size']}²", f"{t['seconds']:.2f}",
                     f"{t['trace_seconds']:.2f}", f"{t['pixel_queries_per_pixel']:.2f}",
                     f"{t['total_queries_per_pixel']:.2f}"] for t in results["turntables"]])
    if results.get("over_relaxation"):
        rows += _table(["grid", "image", "ω (frustum over-relaxation)", "frustum q/px", "total q/px",
                        "call ms (1 thread)"],
                       [[f"{t['resolution']}³", f"{t['size']}²", f"{t['omega']:.2f}",
                         f"{t['frustum_queries_per_pixel']:.3f}", f"{t['total_queries_per_pixel']:.3f}",
                         f"{1e3 * t['call_s']:.1f}"] for t in results["over_relaxation"]])
    if results.get("tile_sizes"):
        rows += _table(["grid", "image", "tile size", "total q/px", "call ms (1 thread)"],
                       [[f"{t['resolution']}³", f"{t['size']}²", t["tile_size"], f"{t['total_queries_per_pixel']:.2f}",
                         f"{1e3 * t['call_s']:.1f}"] for t in results["tile_sizes"]])
    clocks = [(c, c["clock_ghz"]) for c in results["cases"] if c.get("clock_ghz")]
    if clocks:
        rows += ["", "The core's clock over each case's rounds (clock_probe.py, GHz; least / median / greatest): " +
                 "; ".join(f"{c['resolution']}³ {c['size']}² {k['min']:.2f} / {k['median']:.2f} / {k['max']:.2f}"
                           for c, k in clocks) + "."]
    return "\n".join(rows) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolutions", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--frames", type=int, default=36)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--tile-sizes", type=int, nargs="*", default=[8, 16, 32])
    ap.add_argument("--repeats", type=int, default=20, help="timed rounds per configuration (best counts)")
    ap.add_argument("--out", default=str(HERE / "results" / "render.json"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from clock_probe import ClockProbe

    from sdfbake.pipeline.atomic import write_json
    from sdfbake.renderer.turntable import render

    probe = ClockProbe()
    V, F, M = repaired_bunny()
    results = {"cpu_count": os.cpu_count(), "repeats": args.repeats, "cases": [], "turntables": [],
               "tile_sizes": [], "over_relaxation": []}
    for n in args.resolutions:
        grid = bunny_grid(n)
        for size in args.sizes:
            cam = bench_camera(grid, size)
            anchor = EmbreeAnchor(cam, V, F, M)
            runs = {(mode, th): Best(grid, cam, mode=mode, threads=th) for mode in MODES for th in args.threads}
            if size == max(args.sizes):
                for ts in args.tile_sizes:
                    runs[("tile", ts)] = Best(grid, cam, mode="frustum", threads=1, tile_size=ts)
                for om in (1.0, 1.3, 1.6):
                    runs[("omega", om)] = Best(grid, cam, mode="frustum", threads=1, over_relaxation=om)
            clocks = []  # the core's clock at the start of each round (GHz; None: no probe)
            for _ in range(args.repeats):  # alternating rounds: Embree, then every configuration
                clocks.append(probe.ghz())
                anchor.time()
                for r in runs.values():
                    r.time()
            case = {"resolution": n, "size": size, "modes": {},
                    "embree": {"seconds": anchor.best[1], "mrays_per_s": size * size / anchor.best[1] / 1e6,
                               "seconds_by_threads": {str(k): v for k, v in anchor.best.items()},
                               "raygen_seconds": anchor.raygen_seconds,
                               "timed": "scene.run only, float32 rays; 2 threads: two halves of the rays",
                               "clock_ghz_at_best": clock_at_best(clocks, anchor.rounds[1])},
                    "clock_ghz": clock_range(clocks)}
            for mode in MODES:
                case["modes"][mode] = {}
                for th in args.threads:
                    r = runs[(mode, th)]
                    s = {k: v for k, v in r.stats.items() if k != "histogram"}
                    s["mrays_per_s_per_core"] = size * size / s["call_s"] / 1e6 / th
                    s["clock_ghz_at_best"] = clock_at_best(clocks, r.calls)
                    s["mrays_per_gcycle_per_core"] = (s["mrays_per_s_per_core"] / s["clock_ghz_at_best"]
                                                      if s["clock_ghz_at_best"] else None)
                    both = (r.mask == 1) & anchor.hit
                    s["mask_agreement_vs_embree"] = float(((r.mask == 1) == anchor.hit).mean())
                    s["depth_p99_voxels_vs_embree"] = float(
                        np.percentile(np.abs(r.depth[both] - anchor.depth[both]), 99) / grid.voxel_size
                    ) if both.any() else None
                    case["modes"][mode][str(th)] = s
                    log.info("%d³ %d² %-7s %d thr: %.2f frustum + %.2f pixel = %.2f q/px, %.1f ms call "
                             "(%.1f wall), %.2f Mrays/s/core (embree %.1f ms)", n, size, mode, th,
                             s["frustum_queries_per_pixel"], s["pixel_queries_per_pixel"],
                             s["total_queries_per_pixel"], 1e3 * s["call_s"], 1e3 * s["wall_s"],
                             s["mrays_per_s_per_core"], 1e3 * anchor.best[th] if th in anchor.best else -1)
            f1 = case["modes"]["frustum"]["1"]
            case["query_reduction_vs_sphere"] = case["modes"]["sphere"]["1"]["total_queries_per_pixel"] / f1["total_queries_per_pixel"]
            case["query_reduction_vs_pixel"] = case["modes"]["pixel"]["1"]["total_queries_per_pixel"] / f1["total_queries_per_pixel"]
            case["speedup_vs_embree_1_thread"] = anchor.best[1] / f1["call_s"]
            # The same ratio round by round (Embree and the tracer ran back to back), median over
            # the rounds: less sensitive to one lucky or unlucky round than the ratio of bests.
            case["speedup_vs_embree_median_of_rounds"] = {
                str(th): float(np.median(np.array(anchor.rounds[th]) / np.array(runs[("frustum", th)].calls)))
                for th in args.threads}
            if "2" in case["modes"]["frustum"]:
                case["speedup_vs_embree_2_threads"] = anchor.best[2] / case["modes"]["frustum"]["2"]["call_s"]
            results["cases"].append(case)
            for key, r in runs.items():
                if key[0] == "tile":
                    results["tile_sizes"].append({"resolution": n, "size": size, "tile_size": key[1],
                                                  "total_queries_per_pixel": r.stats["total_queries_per_pixel"],
                                                  "call_s": r.call_s})
                elif key[0] == "omega":
                    results["over_relaxation"].append({
                        "resolution": n, "size": size, "omega": key[1], "call_s": r.call_s,
                        "frustum_queries_per_pixel": r.stats["frustum_queries_per_pixel"],
                        "total_queries_per_pixel": r.stats["total_queries_per_pixel"]})
            anchor.pool.shutdown()
            del runs, anchor
        for mode in MODES:
            cams = turntable_views(grid, args.frames, 512)
            t0 = time.perf_counter()
            stats = [render(grid, c, mode=mode, threads=0).stats for c in cams]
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
    md = Path(args.out).with_suffix(".md")
    tmp = md.with_name("." + md.name + ".tmp")
    tmp.write_text(markdown(results))
    os.replace(tmp, md)
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
