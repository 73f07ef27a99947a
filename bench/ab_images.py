"""A/B of tracer builds: are their images byte for byte the same?

Each build (its `_core*.so` imported in place of the installed one) renders the same cases in
its own process — the bunny at 256³ (and one 512³ view), every trace mode, both interpolants,
ambient occlusion on and off, 1 and 4 samples, perspective and orthographic, a render offset —
and prints a SHA-256 of every output array (rgb, depth, normal, mask, queries) and of the query
counts. Builds that agree on every digest render identical images. Exits 1 on any difference.

    .venv/bin/python bench/ab_images.py OLD.so NEW.so [--quick]

A refactor of the tracer that must not change results (a file split, an inlining change) is
checked with this before its instruction counts (bench_instructions.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ARRAYS = ("rgb", "depth", "normal", "mask", "queries")


def cases(quick: bool) -> list[dict]:
    """(grid resolution, image size, mode, interpolation, ao, samples, orthographic, offset)."""
    out = []
    modes = ("frustum", "pixel", "sphere")
    for mode, interp, ao, samples, ortho in itertools.product(modes, ("trilinear", "tetrahedral"), (False, True),
                                                              (1, 4), (False, True)):
        if quick and (ao != (samples == 4) or ortho != (interp == "tetrahedral")):
            continue
        out.append({"n": 256, "size": 256, "mode": mode, "interpolation": interp, "ao": ao, "samples": samples,
                    "orthographic": ortho, "offset": 0.0})
    out.append({"n": 256, "size": 256, "mode": "frustum", "interpolation": "trilinear", "ao": True, "samples": 1,
                "orthographic": False, "offset": 0.01})
    out.append({"n": 512, "size": 512, "mode": "frustum", "interpolation": "trilinear", "ao": False, "samples": 1,
                "orthographic": False, "offset": 0.0})
    return out


def child(so: str, quick: bool) -> dict[str, dict[str, str]]:
    """SHA-256 per output array per case, for one build (run in a fresh process)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.path.insert(0, str(HERE))
    import bench_render as br

    br.use_extension(so)
    from sdfbake.renderer.turntable import render

    out = {}
    for c in cases(quick):
        grid = br.bunny_grid(c["n"])
        cam = br.bench_camera(grid, c["size"])
        if c["orthographic"]:
            cam = dataclasses.replace(cam, orthographic=True, ortho_height=0.6 * grid.voxel_size * grid.resolution)
        r = render(grid, cam, mode=c["mode"], interpolation=c["interpolation"], ao=c["ao"], samples=c["samples"],
                   offset=c["offset"], threads=2)
        key = ",".join(f"{k}={v}" for k, v in c.items())
        out[key] = {name: hashlib.sha256(getattr(r, name).tobytes()).hexdigest() for name in ARRAYS}
        out[key]["hits"] = str(int(r.mask.sum()))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("builds", nargs="*", help="_core*.so files; the first is the reference")
    ap.add_argument("--quick", action="store_true", help="a third of the mode × option cases")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.quick)))
        return 0
    if len(args.builds) < 2:
        ap.error("give at least two builds")
    digests = {}
    for b in args.builds:
        run = subprocess.run([sys.executable, __file__, "--child", b] + (["--quick"] if args.quick else []),
                             capture_output=True, text=True, check=True)
        digests[b] = json.loads(run.stdout.splitlines()[-1])
    ref = digests[args.builds[0]]
    differ = 0
    for b in args.builds[1:]:
        for case, d in ref.items():
            bad = [name for name in d if digests[b][case][name] != d[name]]
            if bad:
                differ += 1
                print(f"{b}: {case}: {', '.join(bad)} differ")
    print(f"{len(ref)} cases × {len(args.builds)} builds: {'identical' if not differ else f'{differ} differ'}")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
