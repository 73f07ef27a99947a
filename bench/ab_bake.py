"""A/B of bake builds: native-kernel times of two or more extension builds in alternating processes.

Each round runs every build once, in its own process (the build's `_core*.so` imported in place
of the installed one), which bakes the repaired bunny at each resolution --reps times; a build's
time per resolution is its best over all rounds (total and each phase). Alternating rounds
spread a slow spell of the machine over all builds. Also prints a hash of each build's grid, so
a change that alters the result shows.

    .venv/bin/python bench/ab_bake.py OLD.so NEW.so [--resolutions 256 512 1024] [--rounds 2]

(Build an older commit's extension with `git worktree add ../sdfbake-old REV && cmake -S ../sdfbake-old
-B ../sdfbake-old/build -DPython_EXECUTABLE=$PWD/.venv/bin/python && cmake --build ../sdfbake-old/build`.)
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
PHASES = ("prepare", "bin", "distance", "sign", "far")


def child(so: str, resolution: int, reps: int) -> dict:
    """Best total and phase seconds, and the grid's hash, for one build (in a fresh process)."""
    import numpy as np
    from bench_bake import canonical

    spec = importlib.util.spec_from_file_location("_core", so)
    core = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(core)
    V, F, _ = canonical("bunny")
    best: dict = {}
    for _ in range(reps):
        t0 = time.perf_counter()
        out = core.bake_sdf(V, F, resolution)
        total = time.perf_counter() - t0
        st = out.pop("stats")
        best["total"] = min(best.get("total", total), total)
        for p in PHASES:
            best[p] = min(best.get(p, st[f"seconds_{p}"]), st[f"seconds_{p}"])
    digest = hashlib.sha256()
    for k in sorted(out):
        digest.update(np.ascontiguousarray(out[k]).tobytes())
    best["grid"] = digest.hexdigest()[:12]
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("builds", nargs="+")
    ap.add_argument("--resolutions", type=int, nargs="+", default=[256, 512, 1024])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.builds[0], int(a.child[0]), int(a.child[1]))))
        return
    for n in a.resolutions:
        best: dict[str, dict] = {}
        for _ in range(a.rounds):
            for so in a.builds:
                out = subprocess.run([sys.executable, __file__, so, "--child", str(n), str(a.reps)],
                                     capture_output=True, text=True, check=True)
                r = json.loads(out.stdout.strip().splitlines()[-1])
                b = best.setdefault(so, r)
                for k in ("total", *PHASES):
                    b[k] = min(b[k], r[k])
        for so, b in best.items():
            phases = " / ".join(f"{b[p]:.3f}" for p in PHASES)
            print(f"{n}³ {Path(so).parent.name}/{Path(so).name}: {b['total']:.3f} s "
                  f"({' / '.join(PHASES)}: {phases}) grid {b['grid']}", flush=True)


if __name__ == "__main__":
    main()
