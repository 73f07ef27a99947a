"""End to end through Snakemake: good and bad meshes in one batch, summary, atomic outputs."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from meshes import icosphere, write_obj

pytestmark = pytest.mark.slow


def _sdfbake(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "sdfbake.pipeline.cli", *args]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch")
    meshes = root / "meshes"
    meshes.mkdir()
    V, F = icosphere(3)
    write_obj(meshes / "ball.obj", V, F)
    (meshes / "noise.ply").write_bytes(np.random.default_rng(0).bytes(3000))
    (meshes / "empty.stl").write_bytes(b"")
    manifest = root / "list.txt"
    manifest.write_text(f"{meshes}\n{root / 'missing.obj'}\n")
    out = root / "out"
    proc = _sdfbake("bake", str(manifest), "-o", str(out), "-j", "2", "--until", "tile",
                    "--resolution", "64", cwd=root)
    return proc, out


def test_batch_finishes_the_good_mesh_and_reports_the_bad_ones(batch):
    proc, out = batch
    assert proc.returncode == 2, proc.stdout + proc.stderr  # some meshes failed, batch finished
    rows = {r["name"]: r for r in csv.DictReader(open(out / "summary.csv"))}
    assert set(rows) == {"ball", "noise", "empty", "missing"}
    assert rows["ball"]["status"] == "stopped after tile"
    for name, problem in [("noise", "noise.ply"), ("empty", "empty"), ("missing", "not found")]:
        assert rows[name]["status"] == "failed"
        assert rows[name]["failed_stage"] == "repair"
        assert problem in rows[name]["reason"].lower()
        assert f"{name}." in rows[name]["reason"]  # names the file


def test_failed_meshes_leave_no_partial_outputs(batch):
    _, out = batch
    for name in ("noise", "empty", "missing"):
        left = sorted(p.name for p in (out / name).iterdir() if p.is_file())
        assert left == ["error.json"], left
    leftovers = [p for p in out.rglob(".*") if p.name.startswith(".") and
                 not p.name.startswith(".sdfbake") and ".snakemake" not in p.parts]
    assert leftovers == []


def test_good_mesh_has_every_output_and_a_loadable_grid(batch):
    import sdfbake

    _, out = batch
    d = out / "ball"
    for f in ("repaired.ply", "repair.json", "sdf.json", "sdf.safetensors", "sdf.vdb", "bake.json"):
        assert (d / f).is_file(), f
    assert not (d / "sdf_exact.npz").exists()  # temp() hand-over removed
    bake = json.loads((d / "bake.json").read_text())
    assert bake["resolution"] == 64 and bake["counts"]["bricks"] > 0
    assert bake["errors"]["quant_max_error_voxels"] <= 0.1
    grid = sdfbake.load_grid(d / "sdf.safetensors")
    # the unit icosphere's centre (world origin) is inside, at depth ~1
    assert grid.sample(np.zeros((1, 3)))[0] < 0
    assert grid.sample(np.array([[0.0, 0.0, 0.999]]))[0] == pytest.approx(0.0, abs=2 * grid.voxel_size)
    info = _sdfbake("info", str(d / "sdf.safetensors"), cwd=out)
    assert info.returncode == 0 and "64³" in info.stdout


def test_bad_config_is_a_clear_error(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("sdf: {resolution: 65}\ninputs: [x.obj]\n")
    proc = _sdfbake("bake", "--config", str(cfg), "-o", str(tmp_path / "o"), cwd=tmp_path)
    assert proc.returncode == 2
    assert "sdf.resolution" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("jobs, rules", [("auto", ["chain"]), ("stage", ["repair", "sdf", "tile"])])
def test_snakefile_runs_directly_with_snakemake(tmp_path, jobs, rules):
    """Plain ``snakemake`` on the Snakefile: one chain job a mesh, or (batch.jobs: stage) one
    job a mesh and stage."""
    from meshes import box_mesh

    mesh = write_obj(tmp_path / "box.obj", *box_mesh())
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"inputs: [{mesh}]\noutput: res\nstop_after: tile\nsdf: {{resolution: 64}}\n"
                   f"batch: {{jobs: {jobs}}}\n")
    snakefile = Path(__file__).parents[1] / "Snakefile"
    proc = subprocess.run([sys.executable, "-m", "snakemake", "-s", str(snakefile), "--configfile",
                           str(cfg), "-n", "-c2"], cwd=tmp_path, capture_output=True, text=True,
                          env={**os.environ}, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    table = proc.stdout[proc.stdout.rindex("Job stats:"):]
    counts = dict(re.findall(r"^(\w+)\s+(\d+)$", table, re.M))
    assert sorted(set(counts) - {"all", "total"}) == sorted(rules), table


def test_plain_snakemake_writes_the_summary_unless_the_cli_does(tmp_path):
    """The Snakefile's own hook writes summary.csv for a plain ``snakemake`` run; under
    ``sdfbake bake`` (SUMMARY_BY_CALLER in the engine's environment) the CLI writes it once."""
    from meshes import box_mesh

    from sdfbake.pipeline.workflow import SUMMARY_BY_CALLER

    mesh = write_obj(tmp_path / "box.obj", *box_mesh())
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"inputs: [{mesh}]\noutput: res\nstop_after: repair\nsdf: {{resolution: 64}}\n")
    cmd = [sys.executable, "-m", "snakemake", "-s", str(Path(__file__).parents[1] / "Snakefile"),
           "--configfile", str(cfg), "-c2"]
    env = {k: v for k, v in os.environ.items() if k != SUMMARY_BY_CALLER}
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={**env, SUMMARY_BY_CALLER: "1"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "res" / "box" / "repair.json").exists()
    assert not (tmp_path / "res" / "summary.csv").exists()
    (tmp_path / "res" / "box" / "repair.json").unlink()  # something to do (the hooks run after jobs)
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = list(csv.DictReader(open(tmp_path / "res" / "summary.csv")))
    assert [r["status"] for r in rows] == ["stopped after repair"]


@pytest.mark.parametrize("args, layout", [
    ([], "chain"),
    (["--executor", "local"], "chain"),
    (["--executor", "slurm"], "stage"),
    (["-e", "cluster-generic", "--jobs", "4"], "stage"),
    (["--executor=slurm"], "stage"),
    (["--profile", "configs/profiles/slurm"], "stage"),
    (["--profile", "configs/profiles/local"], "chain"),
    (["--profile", "no-such-profile"], "chain"),
])
def test_auto_job_layout_follows_the_executor(args, layout, monkeypatch):
    from sdfbake.pipeline.workflow import job_layout, runs_locally

    monkeypatch.chdir(Path(__file__).parents[1])
    assert job_layout("auto", args) == layout
    assert runs_locally(args) == (layout == "chain")  # where `sdfbake bake` starts a fork server
    assert job_layout("stage", []) == "stage" and job_layout("chain", ["--executor", "slurm"]) == "chain"


def _running(pid: int) -> bool:
    import psutil

    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def test_chain_and_stage_layouts_bake_the_same_grid(tmp_path):
    """A chain a mesh (forked from the bake's warm server, its stages forks of the chain) or one
    process a stage: bit-identical grids, the same summary, and every stage's log and
    provenance record."""
    from meshes import box_mesh

    (tmp_path / "in").mkdir()
    mesh = write_obj(tmp_path / "in" / "box.obj", *box_mesh())
    shas = {}
    for jobs in ("chain", "stage"):
        cfg = tmp_path / f"{jobs}.yaml"
        cfg.write_text(f"batch: {{jobs: {jobs}}}\n")
        out = tmp_path / jobs
        proc = _sdfbake("bake", str(mesh), "-o", str(out), "--config", str(cfg), "--until", "tile",
                        "--resolution", "64", "-j", "2", cwd=tmp_path)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        d = out / "box"
        for stage in ("repair", "sdf", "tile"):
            assert (d / "logs" / f"{stage}.log").stat().st_size > 0
            assert (d / "provenance" / f"{stage}.json").exists()
        assert (d / "logs" / "chain.log").exists() == (jobs == "chain")
        if jobs == "chain":  # forked from the bake's warm server, which is gone with the bake
            assert "chain run by the fork server" in (d / "logs" / "chain.log").read_text()
            ready = re.search(r"fork server ready \(pid (\d+)\)",
                              (out / "logs" / "forkserver.log").read_text())
            assert ready and not _running(int(ready[1]))
        shas[jobs] = json.loads((d / "bake.json").read_text())["grid_sha256"]
        rows = list(csv.DictReader(open(out / "summary.csv")))
        assert [r["status"] for r in rows] == ["stopped after tile"]
    assert shas["chain"] == shas["stage"]


def test_sharded_batch_bakes_every_mesh_and_skips_finished_ones_on_rerun(tmp_path):
    """Large-batch mode: one job per shard of meshes, the same outputs, the same summary."""
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for i in range(3):
        V, F = icosphere(2)
        write_obj(meshes / f"s{i}.obj", V * (1 + 0.2 * i), F)
    (meshes / "bad.obj").write_text("v 0 0 0\nf 1 2 3\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"inputs: [{meshes}]\nstop_after: tile\nsdf: {{resolution: 64}}\n"
                   "batch: {shard_size: 2}\n")
    out = tmp_path / "out"
    proc = _sdfbake("bake", "--config", str(cfg), "-o", str(out), "-j", "2", cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert sorted(p.name for p in (out / "shards").glob("*.json") if ".meshes" not in p.name) == \
        ["00000.json", "00001.json"]
    rows = {r["name"]: r for r in csv.DictReader(open(out / "summary.csv"))}
    assert [rows[f"s{i}"]["status"] for i in range(3)] == ["stopped after tile"] * 3
    assert rows["bad"]["status"] == "failed" and "bad.obj" in rows["bad"]["reason"]
    mtime = (out / "s0" / "bake.json").stat().st_mtime_ns
    (out / "shards" / "00000.json").unlink()  # force that shard's job to run again
    proc = _sdfbake("bake", "--config", str(cfg), "-o", str(out), "-j", "2", cwd=tmp_path)
    assert (out / "s0" / "bake.json").stat().st_mtime_ns == mtime  # finished stages skipped
