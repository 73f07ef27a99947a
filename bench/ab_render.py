"""A/B of tracer builds: frame times of two or more extension builds in alternating processes.

Each round runs every build once, in its own process (the build's `_core*.so` imported in place
of the installed one), which renders the bench_render cases (bunny, frustum mode, one thread)
--reps times after a warm-up; a build's time per case is its best over all rounds. Alternating
rounds spread a slow spell of the machine over all builds. Also prints each build's hit count
and depth sum per case, so a change that alters the images shows.

    .venv/bin/python bench/ab_render.py OLD.so NEW.so [--rounds 5] [--reps 6] [--out FILE.json]

(Build an older commit's extension with `git worktree add ../sdfbake-old REV && cmake -S ../sdfbake-old
-B ../sdfbake-old/build -DPython_EXECUTABLE=$PWD/.venv/bin/python && cmake --build ../sdfbake-old/build`.)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CASES = [(256, 512), (256, 1024), (512, 512), (512, 1024)]


def child(so: str, reps: int) -> dict:
    """Best frame time (ms), hits and depth sum per case for one build (run in a fresh process)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.path.insert(0, str(HERE))
    import bench_render as br

    br.use_extension(so)
    from sdfbake.renderer.turntable import render

    out = {}
    for n, size in CASES:
        grid = br.bunny_grid(n)
        cam = br.bench_camera(grid, size)
        r = render(grid, cam, mode="frustum", threads=1)  # warm-up: tables, brick map
        best = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            render(grid, cam, mode="frustum", threads=1)
            best = min(best, time.perf_counter() - t0)
        hit = r.mask == 1
        out[f"{n}/{size}"] = {"ms": 1e3 * best, "hits": int(hit.sum()), "depth_sum": float(r.depth[hit].sum())}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("builds", nargs="*", help="_core*.so files; the first is the reference")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=6)
    ap.add_argument("--out", help="write the results here (JSON)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.reps)))
        return 0
    if len(args.builds) < 2:
        ap.error("give at least two builds")
    best: dict[str, dict[str, float]] = {b: {} for b in args.builds}
    last: dict[str, dict] = {}
    for _ in range(args.rounds):
        for b in args.builds:
            run = subprocess.run([sys.executable, __file__, "--child", b, "--reps", str(args.reps)],
                                 capture_output=True, text=True, check=True)
            last[b] = json.loads(run.stdout.splitlines()[-1])
            for case, v in last[b].items():
                best[b][case] = min(best[b].get(case, float("inf")), v["ms"])
    ref = args.builds[0]
    rows = []
    for b in args.builds:
        cells = "  ".join(f"{c}: {best[b][c]:7.2f} ms ({best[b][c] / best[ref][c]:.3f})" for c in best[b])
        print(f"{b}\n    {cells}")
        print("    hits, depth sum:", {c: (v["hits"], round(v["depth_sum"], 1)) for c, v in last[b].items()})
        rows.append({"build": b, "best_ms": best[b], "vs_first": {c: best[b][c] / best[ref][c] for c in best[b]},
                     "images": last[b]})
    if args.out:
        Path(args.out).write_text(json.dumps({"rounds": args.rounds, "reps": args.reps, "builds": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
