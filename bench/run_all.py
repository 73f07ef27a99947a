"""Run every benchmark, then rebuild BENCHMARKS.md from bench/results/*.md.

    .venv/bin/python bench/run_all.py            # run all, then summarise
    .venv/bin/python bench/run_all.py --summarise-only
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
ROOT = HERE.parent

# (script, results name, section title)
BENCHES = [
    ("bench_bake.py", "bake", "Bake: sdf + tile on the bunny (issue 2)"),
    ("bench_render.py", "render", "Tracer: frustum vs per-pixel, and Embree (issue 3)"),
    ("bench_validate.py", "validate", "Validation cost and the demo (issue 4)"),
    ("bench_dag.py", "dag", "Time to DAG for large manifests (issue 5)"),
    ("bench_hostile.py", "hostile", "Hostile inputs and how each ended (issue 5)"),
    ("bench_resume.py", "resume", "Kill and resume (issue 5)"),
]


def summarise() -> None:
    intro = (ROOT / "bench" / "INTRO.md").read_text() if (ROOT / "bench" / "INTRO.md").exists() else ""
    parts = ["# Benchmarks", "", intro.strip(), ""]
    for script, name, title in BENCHES:
        md = RESULTS / f"{name}.md"
        parts += [f"## {title}", "", f"`.venv/bin/python bench/{script}` → `bench/results/{name}.json`", ""]
        parts += [md.read_text().strip() if md.exists() else "_not run yet_", ""]
    (ROOT / "BENCHMARKS.md").write_text("\n".join(parts).rstrip() + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--summarise-only", action="store_true")
    args = ap.parse_args()
    if not args.summarise_only:
        for script, _, _ in BENCHES:
            if (HERE / script).exists():
                print(f"== {script}", flush=True)
                subprocess.run([sys.executable, str(HERE / script)], check=True)
    summarise()


if __name__ == "__main__":
    main()
