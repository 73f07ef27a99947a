"""A/B of tracer builds: frame times of two or more extension builds in alternating processes.

Each round runs every build once, in its own process (the build's `_core*.so` imported in place
of the installed one), which renders its cases --reps times after a warm-up; a build's time per
case is its best over all rounds. Alternating rounds spread a slow spell of the machine over all
builds. Also prints what each build's images are per case, so a change that alters them shows.

- Default cases: the bench_render cases (the bunny, frustum mode, one thread, primary rays); the
  images are summed up by their hit count and depth sum.
- ``--turntable``: the turntable's default shading (ambient occlusion on, 4 samples) on the 36
  framed 512² cameras of ``render_turntable``, on each cached 256³ turntable grid of --meshes
  (bench_turntable.py bakes them), 2 threads, the whole turntable timed; the images are summed
  up by their hit, AO-query and AA-pixel counts and a digest of their colours.

    .venv/bin/python bench/ab_render.py OLD.so NEW.so [--rounds 5] [--reps 6] [--out FILE.json]
    .venv/bin/python bench/ab_render.py OLD.so NEW.so --turntable [--meshes bunny,cow]

(Build an older commit's extension with `git worktree add ../sdfbake-old REV && cmake -S ../sdfbake-old
-B ../sdfbake-old/build -DPython_EXECUTABLE=$PWD/.venv/bin/python && cmake --build ../sdfbake-old/build`.)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CACHE = HERE / "results" / "cache"
CASES = [(256, 512), (256, 1024), (512, 512), (512, 1024)]


def _best_ms(reps: int, fn, *args, **kwargs) -> float:
    """Best of ``reps`` calls of ``fn(*args, **kwargs)``, milliseconds."""
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        fn(*args, **kwargs)
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def frames(reps: int) -> dict:
    """Best frame time (ms), hits and depth sum per bench_render case."""
    import bench_render as br

    from sdfbake.renderer.turntable import render

    out = {}
    for n, size in CASES:
        grid = br.bunny_grid(n)
        cam = br.bench_camera(grid, size)
        r = render(grid, cam, mode="frustum", threads=1)  # warm-up: tables, brick map
        hit = r.mask == 1
        out[f"{n}/{size}"] = {"ms": _best_ms(reps, render, grid, cam, mode="frustum", threads=1),
                              "images": {"hits": int(hit.sum()), "depth_sum": round(float(r.depth[hit].sum()), 1)}}
    return out


def turntables(reps: int, meshes: list[str]) -> dict:
    """Best AO + AA turntable time (ms), counts and colour digest per cached grid."""
    from sdfbake import load_grid
    from sdfbake.renderer.camera import framed_orbit
    from sdfbake.renderer.turntable import FRAME_FILL, render, surface_hull

    out = {}
    for name in meshes:
        grid = load_grid(CACHE / f"turntable_{name}_256.safetensors")
        cams = framed_orbit(surface_hull(grid), 36, 20.0, 40.0, 512, FRAME_FILL)
        render(grid, cams[0], ao=True, samples=4, threads=2)  # warm-up: tables, brick map
        images: dict = {}
        out[name] = {"ms": _best_ms(reps, _turntable, render, grid, cams, images), "images": images}
    return out


def _turntable(render, grid, cams, images: dict) -> None:
    """The AO + AA frames of ``cams``; their counts and colour digest into ``images``."""
    digest = hashlib.sha256()
    counts = {"hits": 0, "ao_queries": 0, "aa_pixels": 0}
    for cam in cams:
        r = render(grid, cam, ao=True, samples=4, threads=2)
        digest.update(r.rgb.tobytes())
        for k in counts:
            counts[k] += r.stats[k]
    images.update(counts, rgb_sha256=digest.hexdigest()[:16])


def child(so: str, reps: int, meshes: list[str] | None) -> dict:
    """One build's cases (run in a fresh process)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.path.insert(0, str(HERE))
    import bench_render as br

    br.use_extension(so)
    return turntables(reps, meshes) if meshes else frames(reps)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("builds", nargs="*", help="_core*.so files; the first is the reference")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=6)
    ap.add_argument("--turntable", action="store_true", help="the AO + AA turntable cases")
    ap.add_argument("--meshes", default="bunny,cow", help="with --turntable: of bunny, cow, bone, nut")
    ap.add_argument("--out", help="write the results here (JSON)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    meshes = args.meshes.split(",") if args.turntable else None
    if args.child:
        print(json.dumps(child(args.child, args.reps, meshes)))
        return 0
    if len(args.builds) < 2:
        ap.error("give at least two builds")
    best: dict[str, dict[str, float]] = {b: {} for b in args.builds}
    last: dict[str, dict] = {}
    extra = ["--turntable", "--meshes", args.meshes] if args.turntable else []
    for _ in range(args.rounds):
        for b in args.builds:
            run = subprocess.run([sys.executable, __file__, "--child", b, "--reps", str(args.reps), *extra],
                                 capture_output=True, text=True, check=True)
            last[b] = json.loads(run.stdout.splitlines()[-1])
            for case, v in last[b].items():
                best[b][case] = min(best[b].get(case, float("inf")), v["ms"])
    ref = args.builds[0]
    rows = []
    for b in args.builds:
        cells = "  ".join(f"{c}: {best[b][c]:7.2f} ms ({best[b][c] / best[ref][c]:.3f})" for c in best[b])
        print(f"{b}\n    {cells}")
        print("    images:", {c: v["images"] for c, v in last[b].items()})
        rows.append({"build": b, "best_ms": best[b], "vs_first": {c: best[b][c] / best[ref][c] for c in best[b]},
                     "images": {c: v["images"] for c, v in last[b].items()}})
    if args.out:
        Path(args.out).write_text(json.dumps({"rounds": args.rounds, "reps": args.reps, "builds": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
