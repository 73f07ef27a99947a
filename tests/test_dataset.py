"""The dataset index, its splits, the memory-mapped reader, dense exports, the samples stage."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from meshes import icosphere, write_obj

from sdfbake.pipeline import freshness
from sdfbake.pipeline.config import SamplesConfig
from sdfbake.pipeline.dataset import split_of, write_dataset
from sdfbake.pipeline.samples import make_samples, save_samples

CONFIG = {"dataset": {"split_train": 0.8, "split_val": 0.1}}


def _splits(out: Path) -> dict[str, str]:
    return {r["name"]: r["split"] for r in csv.DictReader(open(out / "dataset.csv"))}


def test_splits_stay_when_meshes_are_added_and_follow_the_fractions(tmp_path):
    sources = {f"m{i}": Path(f"/data/meshes/m{i}.obj") for i in range(2000)}
    write_dataset(tmp_path, sources, CONFIG)
    before = _splits(tmp_path)
    more = {**sources, **{f"n{i}": Path(f"/data/new/n{i}.ply") for i in range(500)}}
    write_dataset(tmp_path, more, CONFIG)
    after = _splits(tmp_path)
    assert {k: after[k] for k in before} == before and len(after) == 2500
    counts = {s: list(after.values()).count(s) / len(after) for s in ("train", "val", "test")}
    assert abs(counts["train"] - 0.8) < 0.03 and abs(counts["val"] - 0.1) < 0.02
    assert split_of("/a.obj", 1.0, 0.0) == "train" and split_of("/a.obj", 0.0, 0.0) == "test"


def _mesh_dir(root: Path, name: str, radius: float, gradients: bool = True) -> None:
    """A mesh folder with what the dataset reads: repair.json, bake.json, samples."""
    V, F = icosphere(2)
    V = 0.5 + V * radius
    world = np.diag([2.0, 2.0, 2.0, 1.0])
    d = root / name
    d.mkdir(parents=True)
    s = make_samples(V, F, world, SamplesConfig(enabled=True, near=900, uniform=100,
                                                gradients=gradients), seed=len(name))
    save_samples(d / "samples.npz", s)
    (d / "samples.json").write_text(json.dumps({"near": 900, "uniform": 100, "scale": s.scale,
                                                "normalization": s.normalization}))
    bbox = [V.min(axis=0).tolist(), V.max(axis=0).tolist()]
    (d / "repair.json").write_text(json.dumps({"world_from_canonical": world.tolist(),
                                               "report": {"after": {"bbox": bbox}}}))
    (d / "bake.json").write_text(json.dumps({"resolution": 64, "voxel_size": 2 / 64}))


def test_reader_memory_maps_and_draws_batches_across_meshes(tmp_path):
    from sdfbake import data

    for name, r in (("a", 0.2), ("bb", 0.3), ("ccc", 0.35)):
        _mesh_dir(tmp_path, name, r)
    write_dataset(tmp_path, {n: Path(f"/src/{n}.obj") for n in ("a", "bb", "ccc")},
                  {"dataset": {"split_train": 1.0, "split_val": 0.0}})
    row = next(csv.DictReader(open(tmp_path / "dataset.csv")))
    assert row["samples"] == "a/samples.npz" and row["near"] == "900"
    assert row["bounds_min"].split() == ["0.6", "0.6", "0.6"]
    ds = data.SampleDataset(tmp_path, split="train")
    assert len(ds) == 3 and ds.names == ["a", "bb", "ccc"]
    m = ds[1]
    assert isinstance(m.points, np.memmap) and isinstance(m.distances, np.memmap)
    assert m.points.shape == (1000, 3) and m.normalization == "unit_sphere"
    with np.load(tmp_path / "bb" / "samples.npz") as z:
        assert np.array_equal(z["points"], m.points) and np.array_equal(z["gradients"], m.gradients)
    b = ds.batch(5000, np.random.default_rng(0))
    assert b.points.shape == (5000, 3) and b.distances.shape == (5000,) and b.gradients is not None
    assert set(np.unique(b.mesh)) == {0, 1, 2}
    for i in range(3):  # every drawn row is a row of its mesh
        rows = {tuple(p) for p in ds[i].points.tolist()}
        assert all(tuple(p) in rows for p in b.points[b.mesh == i].tolist())
    again = ds.batch(5000, np.random.default_rng(0))
    assert np.array_equal(again.points, b.points)
    per = ds.batch(64, np.random.default_rng(1), meshes=4)
    assert len(per.mesh) == 64 and all((per.mesh[i * 16:(i + 1) * 16] == per.mesh[i * 16]).all()
                                       for i in range(4))
    world, dist = ds[0].to_world(ds[0].points[:5], ds[0].distances[:5])
    assert world.shape == (5, 3) and np.all(np.abs(dist) < 2.0)
    assert len(data.SampleDataset(tmp_path, split="test")) == 0
    with pytest.raises(data.DatasetError, match="no dataset index"):
        data.SampleDataset(tmp_path / "a")


def test_torch_adapter_on_disk(tmp_path):
    torch = pytest.importorskip("torch")
    from sdfbake import data

    _mesh_dir(tmp_path, "a", 0.2)
    write_dataset(tmp_path, {"a": Path("/src/a.obj")}, CONFIG)
    t = data.torch_dataset(data.SampleDataset(tmp_path), 128)
    item = t[0]
    assert item["points"].shape == (128, 3) and item["sdf"].shape == (128,)
    assert isinstance(item["points"], torch.Tensor)


def test_compressed_samples_are_refused_by_name(tmp_path):
    from sdfbake import data

    np.savez_compressed(tmp_path / "s.npz", points=np.zeros((4, 3), np.float32))
    with pytest.raises(data.DatasetError, match="s.npz: points.npy is compressed"):
        data.open_npz(tmp_path / "s.npz")


# ---- freshness: samples beside the turntable ------------------------------------------------

def _finish(d: Path, stage: str, section: dict) -> None:
    from sdfbake.pipeline.workflow import STAGE_MARKERS

    up = freshness.begin(d, stage, d / "src.obj")
    marker = d / STAGE_MARKERS[stage]
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text("{}")
    freshness.finish(d, stage, section, up)


def test_samples_branch_off_tile_and_go_when_disabled(tmp_path):
    d = tmp_path / "m"
    d.mkdir()
    (d / "src.obj").write_text("")
    on = {"samples": {"enabled": True, "near": 10}}
    for stage in ("repair", "sdf", "tile", "samples", "turntable", "validate"):
        _finish(d, stage, freshness.stage_section(on, freshness.SECTIONS[stage]))  # what each ran with
    (d / "samples.npz").write_bytes(b"x")
    assert freshness.current_stages(d, on, d / "src.obj") == freshness.ORDER
    changed = {"samples": {"enabled": True, "near": 20}}
    assert "samples" not in freshness.current_stages(d, changed, d / "src.obj")
    assert "validate" in freshness.current_stages(d, changed, d / "src.obj")
    freshness.prune_stale(d, {}, d / "src.obj")  # samples off: their outputs go, nothing else
    assert not (d / "samples.npz").exists() and not (d / "samples.json").exists()
    assert (d / "validation.json").exists() and (d / "turntable" / "render.json").exists()
    assert freshness.batch_stages({"stop_after": "validate"}) == \
        ["repair", "sdf", "tile", "turntable", "validate"]
    assert freshness.batch_stages(on, "samples") == ["repair", "sdf", "tile", "samples"]


def test_stop_after_samples_needs_samples_enabled():
    from sdfbake.pipeline.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="stop_after: samples needs samples.enabled"):
        load_config(None, {"stop_after": "samples"})
    with pytest.raises(ConfigError, match="dataset: split_train"):
        load_config(None, {"dataset": {"split_train": 0.95, "split_val": 0.1}})


# ---- dense export -----------------------------------------------------------------------------

def _grid(tmp_path: Path) -> Path:
    from sdfbake.pipeline.config import SdfConfig
    from sdfbake.pipeline.sdf import compute_sdf
    from sdfbake.pipeline.tile import quantize, write_grid

    V, F = icosphere(3)
    world = np.diag([3.0, 3.0, 3.0, 1.0])
    world[:3, 3] = [1.0, -2.0, 0.5]
    tensors, meta, _ = quantize(compute_sdf(0.5 + 0.3 * V, F, SdfConfig(resolution=64)), 8, world)
    write_grid(tmp_path / "g.safetensors", tensors, meta)
    return tmp_path / "g.safetensors"


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sdfbake.pipeline.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def test_export_dense_matches_the_grid_and_records_its_box(tmp_path):
    from sdfbake.pipeline.grid import load_grid

    path = _grid(tmp_path)
    proc = _cli("export", str(path), "--dense", "24", "-o", str(tmp_path / "v.npy"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    dense = np.load(tmp_path / "v.npy")
    meta = json.loads((tmp_path / "v.json").read_text())
    assert dense.shape == (24, 24, 24) and dense.dtype == np.float32
    lo, hi = np.array(meta["lo"]), np.array(meta["hi"])
    assert np.allclose(hi - lo, (hi - lo)[0])  # the surface crop is a cube
    grid = load_grid(path)
    i, j, k = 3, 11, 20
    centre = lo + (np.array([i, j, k]) + 0.5) * (hi - lo) / 24
    assert np.isclose(dense[i, j, k], grid.sample(centre[None])[0], atol=1e-6)
    assert dense.min() < 0 < dense.max() and not np.isnan(dense).any()
    box = _cli("export", str(path), "--dense", "8", "--crop", "0,-1,1,2,0,2",
               "-o", str(tmp_path / "b.npy"), cwd=tmp_path)
    assert box.returncode == 0 and json.loads((tmp_path / "b.json").read_text())["lo"] == [0, -1, 1]


@pytest.mark.parametrize("args, message", [
    (["--dense", "0"], "argument --dense: 0: must be an integer from 1 to 1024"),
    (["--dense", "2000"], "must be an integer from 1 to 1024"),
    (["--dense", "8", "--crop", "1,2"], "--crop 1,2: needs six finite numbers"),
    (["--dense", "8", "-o", "x.txt"], "-o x.txt: the dense export is a .npy file"),
])
def test_export_errors_name_the_option(tmp_path, args, message):
    path = _grid(tmp_path)
    proc = _cli("export", str(path), *args, cwd=tmp_path)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr


# ---- the stage through the workflow -------------------------------------------------------------

@pytest.mark.slow
def test_bake_until_samples_writes_samples_and_the_index(tmp_path):
    from sdfbake import data

    V, F = icosphere(3)
    (tmp_path / "in").mkdir()
    write_obj(tmp_path / "in" / "ball.obj", V, F)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("samples: {near: 2000, uniform: 500, gradients: true}\n")
    out = tmp_path / "out"
    proc = _cli("bake", str(tmp_path / "in"), "-o", str(out), "--config", str(cfg),
                "--until", "samples", "--resolution", "64", "-j", "2", cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    row = next(csv.DictReader(open(out / "dataset.csv")))
    assert row["status"] == "stopped after samples" and row["samples"] == "ball/samples.npz"
    assert row["grid"] == "ball/sdf.safetensors" and row["near"] == "2000"
    ds = data.SampleDataset(out)
    assert len(ds[0]) == 2500 and ds[0].gradients.shape == (2500, 3)
    first = (out / "ball" / "samples.npz").read_bytes()
    # samples off, --until tile: the samples of the earlier batch are removed
    proc = _cli("bake", str(tmp_path / "in"), "-o", str(out), "--until", "tile",
                "--resolution", "64", "-j", "2", cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not (out / "ball" / "samples.npz").exists()
    assert next(csv.DictReader(open(out / "dataset.csv")))["samples"] == ""
    proc = _cli("bake", str(tmp_path / "in"), "-o", str(out), "--config", str(cfg),
                "--until", "samples", "--resolution", "64", "-j", "2", cwd=tmp_path)
    assert proc.returncode == 0 and (out / "ball" / "samples.npz").read_bytes() == first
