"""Instruction and branch-mispredict counts per frame of the frustum tracer (valgrind callgrind).

Wall time on a shared 2-core machine spreads by 5–10 % from run to run; instruction counts do
not. For each case (bunny grid, image size, the camera of bench_render.py, one thread) a child
process renders the frame 2 and then 5 times under callgrind with its branch simulator; the
difference of the inclusive counts of `sdfbake::render`, divided by 3, is one steady-state frame
(the first render's table and brick-map builds cancel out). The child is pinned to one CPU, so
TBB starts no worker threads: otherwise workers take a varying share of the first render's
distance transform, outside `sdfbake::render`'s inclusive count, and the result moves by up to
1 % from run to run; pinned, a build's instruction counts agree to a few thousand (the
mispredicts, which depend on addresses, to about 2 %). Writes
bench/results/instructions.json and .md.

    .venv/bin/python bench/bench_instructions.py [--cases 256x512 512x512 ...] [--extension SO --out F]

Needs valgrind (Debian's `valgrind`). Counts are of the simulated machine: mispredicts are
callgrind's simple predictor's, a relative measure, not the CPU's.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
log = logging.getLogger("bench_instructions")

CHILD = """
import os, sys
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
cpus = sorted(os.sched_getaffinity(0))
os.sched_setaffinity(0, {{cpus[{slot} % len(cpus)]}})  # before TBB starts: no worker threads
sys.path.insert(0, {bench!r})
import bench_render as br
if {extension!r}:
    br.use_extension({extension!r})
from sdfbake.renderer.turntable import render
g = br.bunny_grid({n})
cam = br.bench_camera(g, {size})
for _ in range({renders}):
    r = render(g, cam, mode="frustum", threads=1)
print(r.stats["total_queries_per_pixel"])
"""


def counts(n: int, size: int, renders: int, workdir: Path, extension: str) -> tuple[int, int, int]:
    """(instructions, conditional branches, mispredicts) inclusive in sdfbake::render."""
    out = workdir / f"cg.{n}.{size}.{renders}"
    script = CHILD.format(bench=str(HERE), n=n, size=size, renders=renders, extension=extension, slot=renders)
    subprocess.run(["valgrind", "--tool=callgrind", "--branch-sim=yes", f"--callgrind-out-file={out}",
                    sys.executable, "-c", script], check=True, capture_output=True)
    ann = subprocess.run(["callgrind_annotate", "--inclusive=yes", "--show-percs=no", "--show=Ir,Bc,Bcm", str(out)],
                         check=True, capture_output=True, text=True).stdout
    for line in ann.splitlines():
        if "sdfbake::render[abi" in line:
            ir, bc, bcm = (int(x.replace(",", "")) for x in line.split()[:3])
            return ir, bc, bcm
    raise RuntimeError(f"no sdfbake::render in the callgrind profile {out}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["256x512", "256x1024", "512x512", "512x1024"])
    ap.add_argument("--extension", default="", help="another build's _core*.so to count instead (A/B)")
    ap.add_argument("--out", default=str(HERE / "results" / "instructions.json"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if not shutil.which("valgrind"):
        log.error("bench_instructions: valgrind is not installed (apt-get install valgrind)")
        return 2
    import bench_render as br

    from sdfbake.pipeline.atomic import write_json

    cases = [tuple(int(v) for v in c.split("x")) for c in args.cases]
    for n in sorted({n for n, _ in cases}):
        br.bunny_grid(n)  # bake outside valgrind (cached)
    rows = []
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(2) as pool:
        for n, size in cases:
            lo, hi = (f.result() for f in [pool.submit(counts, n, size, k, Path(tmp), args.extension) for k in (2, 5)])
            ir, bc, bcm = ((b - a) / 3 for a, b in zip(lo, hi))
            rows.append({"resolution": n, "size": size, "instructions": ir, "branches": bc, "mispredicts": bcm,
                         "instructions_per_pixel": ir / size**2})
            log.info("%d³ %d²: %.1f M instructions, %.0f k mispredicts per frame", n, size, ir / 1e6, bcm / 1e3)
    write_json(Path(args.out), {"method": "callgrind --branch-sim=yes, one CPU; (5 renders − 2 renders) / 3",
                                "extension": args.extension or "installed", "cases": rows})
    md = ["| grid | image | instructions / frame | per pixel | branches / frame | mispredicts / frame (callgrind) |",
          "|---|---|---|---|---|---|"]
    md += [f"| {r['resolution']}³ | {r['size']}² | {r['instructions'] / 1e6:.1f} M | {r['instructions_per_pixel']:.0f} | "
           f"{r['branches'] / 1e6:.2f} M | {r['mispredicts'] / 1e3:.0f} k |" for r in rows]
    Path(args.out).with_suffix(".md").write_text("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    raise SystemExit(main())
