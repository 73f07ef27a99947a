"""Training samples: exact distances, the grid's signs, the requested sigmas, determinism."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import subprocess
import sys

import igl
import numpy as np
import pytest
from meshes import box_mesh, icosphere, notched_box, triangle_soup
from scipy import stats

from sdfbake.pipeline.config import SamplesConfig, SdfConfig
from sdfbake.pipeline.samples import UNIFORM, make_samples

# canonical → world: a uniform scale and a translation, as repair writes it
WORLD = np.array([[2.5, 0, 0, -1.0], [0, 2.5, 0, 3.0], [0, 0, 2.5, 0.5], [0, 0, 0, 1]])


def _canonical(V):
    """Fit V into [0.1, 0.9]³ (centred, uniform scale), as the repair stage does."""
    lo, hi = V.min(axis=0), V.max(axis=0)
    return 0.5 + (V - (lo + hi) / 2) * (0.8 / (hi - lo).max())


def _ball():
    V, F = icosphere(3)
    return _canonical(V), F


def _notched():
    V, F = notched_box(0.7)
    return _canonical(V), F


def _soup():
    V, F = icosphere(2)
    Vs, Fs = triangle_soup(_canonical(V), F)
    return Vs, Fs


MESHES = {"ball": _ball, "notched": _notched, "soup": _soup}
SMALL = SamplesConfig(enabled=True, near=3000, uniform=1000, gradients=True)


def _to_canonical(s, points):
    world = points.astype(np.float64) @ np.linalg.inv(s.normalized_from_world)[:3, :3].T \
        + np.linalg.inv(s.normalized_from_world)[:3, 3]
    back = np.linalg.inv(WORLD)
    return world @ back[:3, :3].T + back[:3, 3]


@pytest.mark.parametrize("normalization", ["unit_sphere", "unit_cube", "world"])
@pytest.mark.parametrize("mesh", list(MESHES))
def test_distances_equal_libigls_exact_distance(mesh, normalization):
    V, F = MESHES[mesh]()
    s = make_samples(V, F, WORLD, dataclasses.replace(SMALL, normalization=normalization), seed=1)
    pick = np.random.default_rng(0).choice(len(s.points), 1500, replace=False)
    P = _to_canonical(s, s.points[pick])
    d2, _, _ = igl.point_mesh_squared_distance(P, V, F)
    per_canonical = s.scale * WORLD[0, 0]  # normalized units per canonical unit
    expected = np.sqrt(d2) * per_canonical
    diagonal = np.linalg.norm(np.ptp(V, axis=0)) * per_canonical
    assert np.abs(np.abs(s.distances[pick]) - expected).max() <= 1e-6 * diagonal
    g = s.gradients[pick]
    assert np.allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-5)


def test_normalized_frames():
    V, F = _ball()
    for name, radius, half in (("unit_sphere", 1.0, 1.0), ("unit_cube", None, 0.5)):
        s = make_samples(V, F, WORLD, dataclasses.replace(SMALL, normalization=name), seed=1)
        Vn = _to_normalized(s, V)
        if radius:
            assert np.isclose(np.linalg.norm(Vn, axis=1).max(), radius)
        else:
            assert np.isclose(np.ptp(Vn, axis=0).max(), 1.0)
        u = s.points[s.kind == UNIFORM]
        assert u.min() >= -half and u.max() <= half
        assert np.allclose(s.uniform_box, [[-half] * 3, [half] * 3])


def _to_normalized(s, V):
    world = V @ WORLD[:3, :3].T + WORLD[:3, 3]
    return world @ s.normalized_from_world[:3, :3].T + s.normalized_from_world[:3, 3]


def test_box_samples_match_the_closed_form():
    lo, hi = np.array([0.2, 0.3, 0.25]), np.array([0.8, 0.6, 0.7])
    V, F = box_mesh(lo, hi)
    s = make_samples(V, F, np.eye(4), dataclasses.replace(SMALL, normalization="world"), seed=3)
    p = s.points.astype(np.float64)
    q = np.abs(p - (lo + hi) / 2) - (hi - lo) / 2
    exact = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    assert np.abs(s.distances - exact).max() < 1e-6
    grad_ok = np.abs(exact) > 1e-3
    assert (np.sign(s.distances[grad_ok]) == np.sign(exact[grad_ok])).all()


@pytest.mark.parametrize("mesh", list(MESHES))
def test_signs_agree_with_the_grids(mesh, tmp_path):
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.pipeline.sdf import compute_sdf
    from sdfbake.pipeline.tile import quantize, write_grid

    V, F = MESHES[mesh]()
    n = 64
    tensors, meta, _ = quantize(compute_sdf(V, F, SdfConfig(resolution=n)), 8, WORLD)
    write_grid(tmp_path / "g.safetensors", tensors, meta)
    grid = load_grid(tmp_path / "g.safetensors")
    cfg = dataclasses.replace(SMALL, near=4000, uniform=4000, sigmas=(2.0, 0.5),
                              sigma_unit="voxels", normalization="world")
    s = make_samples(V, F, WORLD, cfg, seed=2, resolution=n)
    on_grid = grid.sample(s.points.astype(np.float64))
    voxel = grid.voxel_size
    away = np.isfinite(on_grid) & (np.abs(s.distances) > 1.0 * voxel)
    assert away.sum() > 3000
    assert (np.sign(on_grid[away]) == np.sign(s.distances[away])).all()


def test_near_offsets_follow_the_requested_sigmas():
    """On a fine sphere the distance of a near sample is its offset along the normal, so
    |d| / σ is half-normal: Kolmogorov–Smirnov per sigma, and the median at 0.674."""
    V, F = icosphere(5)
    V = _canonical(V)
    cfg = SamplesConfig(enabled=True, near=40000, uniform=0, sigmas=(0.01, 0.002),
                        normalization="unit_sphere")
    s = make_samples(V, F, WORLD, cfg, seed=4)
    for k, sigma in enumerate(s.sigmas):
        ratio = np.abs(s.distances[s.kind == k]) / sigma
        assert len(ratio) == 20000
        assert stats.kstest(ratio, "halfnorm").statistic < 0.015, k
        assert abs(np.median(ratio) - 0.6745) < 0.02
    assert np.allclose(s.sigmas, [0.01, 0.002])  # sphere unit: fractions of the radius 1


def _hash(s) -> str:
    h = hashlib.sha256()
    for a in (s.points, s.distances, s.gradients, s.kind):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_the_same_seed_gives_the_same_bytes_and_another_seed_others():
    V, F = _soup()
    a = make_samples(V, F, WORLD, SMALL, seed=[5, 7])
    b = make_samples(V, F, WORLD, SMALL, seed=[5, 7])
    c = make_samples(V, F, WORLD, SMALL, seed=[6, 7])
    assert _hash(a) == _hash(b) != _hash(c)


HASH_SCRIPT = """
import hashlib, sys
import numpy as np
sys.path.insert(0, {tests!r})
from test_samples import SMALL, WORLD, _hash, _notched
from sdfbake.pipeline.samples import make_samples
V, F = _notched()
print(_hash(make_samples(V, F, WORLD, SMALL, seed=9)))
"""


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two cores")
def test_the_bytes_do_not_depend_on_the_number_of_threads():
    """The winding numbers run on every core the process may use: one core against all."""
    script = HASH_SCRIPT.format(tests=os.path.dirname(__file__))
    cores = sorted(os.sched_getaffinity(0))
    one = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         preexec_fn=lambda: os.sched_setaffinity(0, cores[:1]), check=True)
    every = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                           check=True)
    assert one.stdout.strip() == every.stdout.strip() != ""


def test_counts_split_over_sigmas_and_bad_meshes_name_the_file():
    from sdfbake.pipeline.errors import BakeError

    V, F = _ball()
    s = make_samples(V, F, WORLD, dataclasses.replace(SMALL, near=1001, sigmas=(1e-3, 2e-3, 3e-3)))
    assert np.bincount(s.kind[s.kind >= 0]).tolist() == [334, 334, 333]
    assert s.points.dtype == np.float32 and s.distances.dtype == np.float32
    flat = np.array([[0.1, 0.1, 0.5], [0.2, 0.2, 0.5], [0.3, 0.3, 0.5]])
    with pytest.raises(BakeError, match="m.obj: samples: .*no area"):
        make_samples(flat, np.array([[0, 1, 2]]), WORLD, SMALL, path="m.obj")
