"""A/B of tracer builds on the turntable's default shading: ambient occlusion on, 4 samples.

Each round runs every build once, in its own process (the build's `_core*.so` imported in place
of the installed one), which traces the 36 framed 512² cameras of ``render_turntable`` on each
cached 256³ turntable grid (bench_turntable.py bakes them) --reps times after a warm-up, with 2
threads; a build's time per grid is its best over all rounds. Alternating rounds spread a slow
spell of the machine over all builds. Also prints each build's hit, AO-query and AA-pixel
counts and a digest of the frames, so a change that alters the images shows.

    .venv/bin/python bench/ab_turntable.py OLD.so NEW.so [--rounds 3] [--reps 2] [--meshes bunny,cow]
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


def child(so: str, reps: int, meshes: list[str]) -> dict:
    """Best turntable trace time (s), counts and frame digest per grid for one build."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.path.insert(0, str(HERE))
    import bench_render as br

    br.use_extension(so)
    from sdfbake import load_grid
    from sdfbake.renderer.camera import framed_orbit
    from sdfbake.renderer.turntable import FRAME_FILL, render, surface_hull

    out = {}
    for name in meshes:
        grid = load_grid(CACHE / f"turntable_{name}_256.safetensors")
        cams = framed_orbit(surface_hull(grid), 36, 20.0, 40.0, 512, FRAME_FILL)
        render(grid, cams[0], ao=True, samples=4, threads=2)  # warm-up: tables, brick map
        best = float("inf")
        for _ in range(reps):
            digest = hashlib.sha256()
            counts = {"hits": 0, "ao_queries": 0, "aa_pixels": 0}
            t0 = time.perf_counter()
            for cam in cams:
                r = render(grid, cam, ao=True, samples=4, threads=2)
                digest.update(r.rgb.tobytes())
                for k in counts:
                    counts[k] += r.stats[k]
            best = min(best, time.perf_counter() - t0)
        out[name] = {"s": best, **counts, "rgb_sha256": digest.hexdigest()[:16]}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("builds", nargs="*", help="_core*.so files; the first is the reference")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--meshes", default="bunny,cow", help="of bunny, cow, bone, nut")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    meshes = args.meshes.split(",")
    if args.child:
        print(json.dumps(child(args.child, args.reps, meshes)))
        return 0
    if len(args.builds) < 2:
        ap.error("give at least two builds")
    best: dict[str, dict[str, float]] = {b: {} for b in args.builds}
    last: dict[str, dict] = {}
    for _ in range(args.rounds):
        for b in args.builds:
            run = subprocess.run([sys.executable, __file__, "--child", b, "--reps", str(args.reps),
                                  "--meshes", args.meshes], capture_output=True, text=True, check=True)
            last[b] = json.loads(run.stdout.splitlines()[-1])
            for m, v in last[b].items():
                best[b][m] = min(best[b].get(m, float("inf")), v["s"])
    ref = args.builds[0]
    for b in args.builds:
        cells = "  ".join(f"{m}: {best[b][m]:.3f} s ({best[b][m] / best[ref][m]:.3f})" for m in best[b])
        print(f"{b}\n    {cells}")
        print("    counts, rgb digest:", {m: {k: v for k, v in r.items() if k != "s"} for m, r in last[b].items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
