"""Crash safety, reproducibility and a real batch on a cluster executor."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from meshes import box_mesh, icosphere, write_obj

pytestmark = pytest.mark.slow


def _meshes(folder: Path, n: int) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        V, F = icosphere(2 + i % 2)
        write_obj(folder / f"ball{i}.obj", V * (1.0 + 0.1 * i) + i, F)
    return folder


def _bake_cmd(inputs: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "sdfbake.pipeline.cli", "bake", str(inputs), "-o", str(out),
            "--until", "tile", "--resolution", "64", *extra]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_sigkill_mid_batch_then_rerun_finishes_redoing_only_the_unfinished(tmp_path):
    import sdfbake

    meshes = _meshes(tmp_path / "in", 6)
    out = tmp_path / "out"
    proc = subprocess.Popen(_bake_cmd(meshes, out, "-j", "1"), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    done_before: dict[str, float] = {}
    while time.monotonic() < deadline:
        done_before = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/bake.json")}
        if len(done_before) >= 3:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the CLI, snakemake and the running stage
    proc.wait()
    done_before = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/bake.json")}
    assert 3 <= len(done_before) < 6, "the batch finished before it could be killed"
    # The newest mesh may have been killed after its file was renamed into place but before
    # Snakemake recorded the job as complete: Snakemake rightly redoes that one.
    newest = max(done_before, key=done_before.get)
    del done_before[newest]

    rerun = subprocess.run(_bake_cmd(meshes, out, "-j", "2"), capture_output=True, text=True,
                           timeout=300)
    assert rerun.returncode == 0, rerun.stdout[-3000:] + rerun.stderr[-3000:]
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["status"] for r in rows] == ["stopped after tile"] * 6
    for name, mtime in done_before.items():  # finished meshes were not redone
        assert (out / name / "bake.json").stat().st_mtime_ns == mtime, name
    for grid in out.glob("*/sdf.safetensors"):  # nothing corrupt: every checksum verifies
        sdfbake.load_grid(grid, verify=True)
    assert not [p for p in out.rglob(".*.*") if p.is_file() and ".snakemake" not in p.parts
                and p.name not in (".sdfbake-config.yaml", ".sdfbake.lock")]


def test_same_input_and_config_give_a_bit_identical_grid_whatever_the_processes(tmp_path):
    from sdfbake.pipeline.config import load_config
    from sdfbake.pipeline.stages import run_chain

    V, F = box_mesh()
    src = write_obj(tmp_path / "box.obj", V, F)
    cfg = load_config(None, {"sdf": {"resolution": 128}}).to_dict()
    hashes = []
    for threads in (1, 2):
        d = tmp_path / f"t{threads}" / "box"
        status = run_chain("box", str(src), d, cfg, "tile", threads)
        assert status["status"] == "ok", (d / "error.json").read_text() if (d / "error.json").exists() else ""
        bake = json.loads((d / "bake.json").read_text())
        assert bake["grid_sha256"] == _sha(d / "sdf.safetensors")
        hashes.append(bake["grid_sha256"])
    assert hashes[0] == hashes[1]


def test_a_batch_on_the_generic_cluster_executor_runs_each_job_as_its_own_process(tmp_path):
    """The submit command starts every job script as a separate local process: jobs share
    nothing but files."""
    meshes = _meshes(tmp_path / "in", 3)
    out = tmp_path / "out"
    profile = Path(__file__).parents[1] / "configs" / "profiles" / "cluster-generic"
    submit = tmp_path / "submit.sh"
    submitted = tmp_path / "submitted.txt"
    # a "scheduler": log the job script, start it detached, print a job id
    submit.write_text(f'#!/bin/sh\necho "$1" >> {submitted}\n'
                      'setsid sh "$1" > /dev/null 2>&1 < /dev/null &\necho $!\n')
    submit.chmod(0o755)
    proc = subprocess.run(
        _bake_cmd(meshes, out, "--snakemake-args", "--profile", str(profile),
                  "--cluster-generic-submit-cmd", str(submit), "--jobs", "4",
                  "--group-components", "mesh=1"),
        capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["status"] for r in rows] == ["stopped after tile"] * 3
    scripts = submitted.read_text().split()
    # one cluster job per mesh: its three stages grouped, run as a process of its own
    assert len(scripts) == 3 and all("mesh_repair_sdf_tile" in s for s in scripts), scripts
