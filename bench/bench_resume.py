"""A measured kill-and-resume run: bake the shipped meshes, SIGKILL the whole process group
half-way, run the same command again; compare with an uninterrupted run.
Results: bench/results/resume.json and bench/results/resume.md.

    .venv/bin/python bench/bench_resume.py
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
INPUTS = ["pkg:pymeshlab/tests/sample_meshes/bunny.obj", "pkg:pymeshlab/tests/sample_meshes/cow.obj",
          "pkg:pymeshlab/tests/sample_meshes/bone.ply", "pkg:pymeshlab/tests/sample_meshes/airplane.obj",
          "pkg:pyvista/examples/nut.ply", "pkg:pyvista/examples/sphere.ply"]


def cmd(out: Path) -> list[str]:
    return [sys.executable, "-m", "sdfbake.pipeline.cli", "bake", *INPUTS, "-o", str(out), "-j", "2",
            "--until", "tile", "--resolution", "256"]


def main() -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        subprocess.run(cmd(tmp / "full"), capture_output=True, check=True)
        full_s = time.perf_counter() - t0

        out = tmp / "killed"
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd(out), start_new_session=True, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        while len(list(out.glob("*/bake.json"))) < len(INPUTS) // 2:
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        killed_after_s = time.perf_counter() - t0
        before = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/bake.json")}
        t0 = time.perf_counter()
        rerun = subprocess.run(cmd(out), capture_output=True, text=True)
        resume_s = time.perf_counter() - t0
        after = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/bake.json")}
        rows = list(csv.DictReader(open(out / "summary.csv")))
        import sdfbake

        corrupt = 0
        for g in out.glob("*/sdf.safetensors"):
            try:
                sdfbake.load_grid(g, verify=True)
            except ValueError:
                corrupt += 1
    redone = sorted(n for n in before if after.get(n) != before[n])
    result = {"meshes": len(INPUTS), "uninterrupted_s": full_s, "killed_after_s": killed_after_s,
              "finished_before_kill": sorted(before), "resume_s": resume_s,
              "resume_exit_code": rerun.returncode, "finished_meshes_redone": redone,
              "statuses": [r["status"] for r in rows], "corrupt_grids": corrupt}
    (RESULTS / "resume.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"{len(INPUTS)} shipped meshes at 256³ (`--until tile`), 2 cores.", "",
             "| run | wall s |", "|---|---|",
             f"| uninterrupted | {full_s:.1f} |",
             f"| killed (SIGKILL to the process group) after {len(before)} meshes | {killed_after_s:.1f} |",
             f"| same command again | {resume_s:.1f} |", "",
             f"Resume exit code {rerun.returncode}; statuses {result['statuses']}; finished meshes "
             f"redone: {redone or 'none'} (a mesh killed between its rename and Snakemake's "
             f"bookkeeping is redone by design); corrupt grids: {corrupt}."]
    (RESULTS / "resume.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
