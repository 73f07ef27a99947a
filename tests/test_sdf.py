"""Stage 2 (pipeline/sdf.py): sparse exact SDF, checked against closed forms and brute force."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from sdfbake.pipeline import sdf as sdfmod
from sdfbake.pipeline.config import SdfConfig
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.sdf import build_sparse, compute_sdf, estimate_memory_mb

SQRT3 = math.sqrt(3.0)


# ---- small meshes, built here so this file stands alone --------------------------------------

def icosphere(subdivisions: int, radius: float, center) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic sphere, outward winding; vertices on the sphere."""
    t = (1.0 + 5 ** 0.5) / 2.0
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], np.int64)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(subdivisions):
        edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = V[uniq[:, 0]] + V[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(3, -1).T + len(V)  # midpoints of edges 01, 12, 20 of each face
        V = np.concatenate([V, mid])
        F = np.concatenate([np.stack([F[:, 0], m[:, 0], m[:, 2]], 1), np.stack([F[:, 1], m[:, 1], m[:, 0]], 1),
                            np.stack([F[:, 2], m[:, 2], m[:, 1]], 1), m])
    return V * radius + np.asarray(center, float), F


def box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box, 12 outward triangles."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * (hi - lo) + lo
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int64)
    return V, F


def bunny_unit_cube() -> tuple[np.ndarray, np.ndarray]:
    """pymeshlab's sample bunny fitted into the unit cube with 5 % padding."""
    igl = pytest.importorskip("igl")
    spec = importlib.util.find_spec("pymeshlab")
    if spec is None:
        pytest.skip("pymeshlab is not installed")
    path = Path(next(iter(spec.submodule_search_locations))) / "tests" / "sample_meshes" / "bunny.obj"
    if not path.exists():
        pytest.skip(f"{path} is missing")
    V, F = igl.read_triangle_mesh(str(path))
    lo, hi = V.min(0), V.max(0)
    return (V - (lo + hi) / 2) / (hi - lo).max() * 0.9 + 0.5, F.astype(np.int64)


# ---- slow, obvious references -----------------------------------------------------------------

def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Ericson, Real-Time Collision Detection §5.1.5, vectorised: p (m,1,3), a/b/c (1,k,3) → (m,k,3)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        v, w = vb * denom, vc * denom
        out = a + ab * v[..., None] + ac * w[..., None]  # interior
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        t_ac = d2 / (d2 - d6)
        t_ab = d1 / (d1 - d3)
    cases = [  # later cases override earlier ones, so list them from least to most specific
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + (c - b) * t_bc[..., None]),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * t_ac[..., None]),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * t_ab[..., None]),
        ((d6 >= 0) & (d5 <= d6), np.broadcast_to(c, out.shape)),
        ((d3 >= 0) & (d4 <= d3), np.broadcast_to(b, out.shape)),
        ((d1 <= 0) & (d2 <= 0), np.broadcast_to(a, out.shape)),
    ]
    for mask, q in cases:
        out = np.where(mask[..., None], q, out)
    return out


def brute_distance(points: np.ndarray, V: np.ndarray, F: np.ndarray, chunk: int = 16) -> np.ndarray:
    """Unsigned distance from each point to the nearest of all triangles (no acceleration)."""
    a, b, c = V[F[:, 0]][None], V[F[:, 1]][None], V[F[:, 2]][None]
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk, None, :]
        q = closest_point_on_triangles(p, a, b, c)
        out[s:s + chunk] = np.sqrt(((q - p) ** 2).sum(-1).min(axis=1))
    return out


def convex_inside(points: np.ndarray, V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Inside a closed convex mesh with outward faces: behind every face plane."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    return (np.einsum("fk,pfk->pf", n, points[:, None, :] - V[F[:, 0]][None]) < 0).all(axis=1)


def stored_samples(sdf) -> tuple[np.ndarray, np.ndarray]:
    """Canonical positions (nb*729, 3) and values of every stored brick sample, in storage order."""
    r = np.arange(9)
    local = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    ijk = sdf.brick_coord[:, None, :].astype(np.int64) * 8 + local[None]
    return ijk.reshape(-1, 3) / sdf.resolution, sdf.brick_values.reshape(-1).astype(np.float64)


def sphere_oracle(center, radius):
    c = np.asarray(center, float)
    return lambda p: np.linalg.norm(p - c, axis=1) - radius


def cfg(resolution: int, engine: str = "native", **kw) -> SdfConfig:
    return dataclasses.replace(SdfConfig(), resolution=resolution, workers=1, engine=engine, **kw)


ENGINES = ["native", "libigl"]


def stored_error(stored: np.ndarray, truth: np.ndarray, sdf) -> np.ndarray:
    """How far stored magnitudes are from what they must be, for points at unsigned distance
    ``truth``: the distance itself (libigl); for the native engine the distance up to the clamp
    (band + √3 voxels), and beyond it any lower bound of at least the clamp."""
    stored = np.abs(stored)
    if sdf.report.get("engine") != "native":
        return np.abs(stored - truth)
    clamp = sdf.report["clamp_voxels"] * sdf.voxel_size
    exact = truth < clamp * (1 - 1e-6)
    beyond = np.maximum(np.maximum(clamp - stored, 0), np.maximum(stored - truth, 0))
    return np.where(exact, np.abs(stored - truth), beyond)


# ---- the generic builder on a closed form -------------------------------------------------------

@pytest.mark.parametrize("resolution", [64, 72, 256])
def test_analytic_sphere_layout_values_and_active_set(resolution):
    center, radius = (0.43, 0.51, 0.57), 0.27  # off-centre: an axis swap shows
    oracle = sphere_oracle(center, radius)
    sdf = build_sparse(oracle, resolution, band_voxels=3.0)
    N, h = resolution, 1.0 / resolution
    B, T = N // 8, -(-N // 64)
    assert sdf.tile_child.shape == sdf.tile_value.shape == (T, T, T)
    assert sdf.node_child.shape == sdf.node_value.shape == (len(sdf.node_coord), 8, 8, 8)
    assert sdf.brick_values.shape == (len(sdf.brick_coord), 9, 9, 9)
    assert sdf.tile_child.dtype == sdf.node_child.dtype == sdf.brick_coord.dtype == np.int32
    assert sdf.node_value.dtype == sdf.tile_value.dtype == sdf.brick_values.dtype == np.float32

    # stored values are the oracle's at h * (8 b + local), x-major
    pts, vals = stored_samples(sdf)
    np.testing.assert_array_equal(vals, oracle(pts).astype(np.float32))

    # active bricks: exactly those whose centre is within band + 4√3 h
    g = np.stack(np.meshgrid(*[np.arange(B)] * 3, indexing="ij"), -1).reshape(-1, 3)
    d_centre = oracle((g * 8 + 4) * h)
    expect = {tuple(b) for b in g[np.abs(d_centre) - 4 * SQRT3 * h <= 3.0 * h]}
    assert {tuple(b) for b in sdf.brick_coord} == expect

    # numbering: nodes in tile (x,y,z) order, bricks in node order then x, y, z
    nodes = [tuple(t) for t in sdf.node_coord]
    assert nodes == sorted(nodes)
    assert np.array_equal(sdf.tile_child[tuple(sdf.node_coord.T)], np.arange(len(nodes)))
    bc = sdf.brick_coord.astype(np.int64)
    node_of = sdf.tile_child[bc[:, 0] // 8, bc[:, 1] // 8, bc[:, 2] // 8].astype(np.int64)
    rank = ((node_of * 8 + bc[:, 0] % 8) * 8 + bc[:, 1] % 8) * 8 + bc[:, 2] % 8
    assert np.all(np.diff(rank) > 0)
    for i, (bx, by, bz) in enumerate(sdf.brick_coord):
        node = sdf.tile_child[bx // 8, by // 8, bz // 8]
        assert sdf.node_child[node, bx % 8, by % 8, bz % 8] == i

    # far bricks: value = sign · (|d(centre)| − 4√3 h), rounded toward zero, > band
    for n, (tx, ty, tz) in enumerate(sdf.node_coord):
        for lx, ly, lz in np.argwhere(sdf.node_child[n] < 0):
            b = np.array([tx * 8 + lx, ty * 8 + ly, tz * 8 + lz])
            v = sdf.node_value[n, lx, ly, lz]
            if np.any(b >= B):
                assert v == np.inf
                continue
            d = oracle(((b * 8 + 4) * h)[None])[0]
            want = np.sign(d) * (abs(d) - 4 * SQRT3 * h)
            assert abs(v) <= abs(want) and abs(v - want) <= 1e-6 * abs(want) and abs(v) > 3.0 * h
    assert np.all(sdf.node_value[sdf.node_child >= 0] == 0)


def test_far_tiles_conservative_on_analytic_sphere():
    oracle = sphere_oracle((0.2, 0.3, 0.25), 0.12)
    sdf = build_sparse(oracle, 512, band_voxels=3.0, far_min_step_voxels=8.0)
    assert (sdf.tile_child < 0).sum() > 0 and sdf.report["tiles_far"] > 0
    rng = np.random.default_rng(1)
    p = rng.random((200_000, 3))
    kind, value = sdf.locate(p)
    truth = oracle(p)
    far = kind > 0
    assert (kind == 2).sum() > 1000 and (kind == 1).sum() > 1000
    assert np.all(np.abs(value[far]) <= np.abs(truth[far]))
    assert np.all(np.sign(value[far]) == np.sign(truth[far]))
    assert np.all(np.abs(value[far]) > 3.0 / 512)
    far_tiles = sdf.tile_value[sdf.tile_child < 0]
    assert np.all(np.abs(far_tiles) >= 8.0 / 512)
    # inside stored bricks, trilinear of an exact field: within h²-ish of the truth
    assert np.max(np.abs(value[~far] - truth[~far])) < 0.5 / 512


def test_sample_and_dense_agree_with_stored_values():
    oracle = sphere_oracle((0.5, 0.45, 0.55), 0.3)
    sdf = build_sparse(oracle, 64)
    dense = sdf.to_dense()
    assert dense.shape == (65, 65, 65)
    for (bx, by, bz), vals in zip(sdf.brick_coord, sdf.brick_values, strict=True):
        np.testing.assert_array_equal(dense[8 * bx:8 * bx + 9, 8 * by:8 * by + 9, 8 * bz:8 * bz + 9], vals)
    grid = np.stack(np.meshgrid(*[np.arange(65) / 64] * 3, indexing="ij"), -1).reshape(-1, 3)
    truth = oracle(grid).reshape(65, 65, 65)
    assert np.all(np.abs(dense) <= np.abs(truth) + 1e-6)
    assert np.all(np.sign(dense) == np.sign(truth))


def test_builder_rejects_bad_resolution():
    with pytest.raises(ValueError, match="multiple of 8"):
        build_sparse(sphere_oracle((0.5,) * 3, 0.3), 60)


# ---- the mesh oracle -----------------------------------------------------------------------------

def mesh_cases():
    yield "icosphere", icosphere(3, 0.3, (0.48, 0.5, 0.53)), 64
    yield "box", box_mesh((0.2, 0.25, 0.3), (0.8, 0.7, 0.75)), 64


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("name,mesh,resolution", list(mesh_cases()), ids=lambda x: x if isinstance(x, str) else "")
def test_mesh_values_exact_and_far_field_conservative(name, mesh, resolution, engine):
    V, F = mesh
    sdf = compute_sdf(V, F, cfg(resolution, engine))
    diag = np.linalg.norm(V.max(0) - V.min(0))
    rng = np.random.default_rng(2)
    pts, vals = stored_samples(sdf)
    pick = rng.choice(len(pts), 600, replace=False)
    truth = brute_distance(pts[pick], V, F)
    inside = convex_inside(pts[pick], V, F)
    err = stored_error(vals[pick], truth, sdf)
    assert err.max() <= 1e-6 * diag, f"{name}: max error {err.max()}"
    far_enough = truth > 1e-9
    assert np.all((vals[pick] < 0)[far_enough] == inside[far_enough])

    p = rng.random((4000, 3))
    kind, value = sdf.locate(p)
    far = kind > 0
    assert far.sum() > 500
    d = brute_distance(p[far], V, F)
    assert np.all(np.abs(value[far]) <= d)
    assert np.all((value[far] < 0) == convex_inside(p[far], V, F))


@pytest.mark.parametrize("engine", ENGINES)
def test_bunny_values_exact_and_far_field_conservative(engine):
    igl = pytest.importorskip("igl")
    V, F = bunny_unit_cube()
    sdf = compute_sdf(V, F, cfg(128, engine, far_min_step_voxels=4.0))
    diag = np.linalg.norm(V.max(0) - V.min(0))
    rng = np.random.default_rng(3)
    pts, vals = stored_samples(sdf)
    pick = rng.choice(len(pts), 150, replace=False)
    truth = brute_distance(pts[pick], V, F, chunk=4)
    assert stored_error(vals[pick], truth, sdf).max() <= 1e-6 * diag
    inside = igl.winding_number(V, F, pts[pick]) > 0.5  # exact solid angles, the slow reference
    clear = truth > 1.0 / 128
    assert np.all((vals[pick] < 0)[clear] == inside[clear])

    p = rng.random((3000, 3))
    kind, value = sdf.locate(p)
    far = np.flatnonzero(kind > 0)[:150]
    assert len(far) == 150
    d = brute_distance(p[far], V, F, chunk=4)
    assert np.all(np.abs(value[far]) <= d)
    assert np.all((value[far] < 0) == (igl.winding_number(V, F, p[far]) > 0.5))


def test_sign_propagation_matches_per_point_winding_number():
    """The split path (signs mostly propagated) equals querying every sample's side."""
    V, F = bunny_unit_cube()
    with sdfmod.MeshOracle(V, F, workers=1) as oracle:
        fast = build_sparse(oracle, 64)
        plain = build_sparse(lambda p: oracle(p), 64)  # a plain callable: every sign queried
    assert fast.report["sign_queries"] < 0.5 * plain.report["queries"]
    np.testing.assert_array_equal(fast.brick_values, plain.brick_values)
    np.testing.assert_array_equal(fast.node_value, plain.node_value)


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("defect", ["hole", "flipped"])
def test_sign_survives_holes_and_flipped_faces(defect, engine):
    center, radius = np.array([0.5, 0.5, 0.5]), 0.35
    # faces (edge ≈ 0.7 voxel) well below the 2-voxel margin: the winding number averages the
    # flipped ones out there (at edge ≈ 1.5 voxels, 20 % flips give w ≈ 0.48 at 2 voxels inside)
    V, F = icosphere(5, radius, center)
    rng = np.random.default_rng(4)
    if defect == "hole":
        centroids = V[F].mean(axis=1)
        pole = center + [0.0, 0.0, radius]
        bad = F[np.argsort(np.linalg.norm(centroids - pole, axis=1))[16:]]  # a hole ≈ 3 voxels wide
    else:
        bad = F.copy()
        flip = rng.random(len(F)) < 0.2
        bad[flip] = bad[flip][:, ::-1]
    N = 64
    sdf = compute_sdf(V, bad, cfg(N, engine))
    # the closed polyhedron lies between the spheres of radius r and r − sagitta (< 3e-4 here),
    # so beyond 2 voxels from the sphere its side is the sphere's
    edge = np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1).max()
    sagitta = edge ** 2 / (4 * radius)
    pts, vals = stored_samples(sdf)
    p = np.concatenate([pts, rng.random((50000, 3))])
    kind, value = sdf.locate(p)
    value[: len(pts)] = vals  # stored samples as stored, random points as looked up
    r = np.linalg.norm(p - center, axis=1)
    clear = np.abs(r - radius) > 2.0 / N + sagitta
    assert clear[: len(pts)].sum() > 5000 and (clear & (kind > 0)).sum() > 5000
    np.testing.assert_array_equal((value < 0)[clear], (r < radius)[clear])


@pytest.mark.parametrize("engine", ENGINES)
def test_workers_do_not_change_a_bit(monkeypatch, engine):
    monkeypatch.setattr(sdfmod, "MIN_PARALLEL_POINTS", 1000)  # send even small queries to the pool
    monkeypatch.setattr(sdfmod, "CHUNK_POINTS", 4096)
    V, F = icosphere(3, 0.3, (0.5, 0.52, 0.47))
    one = compute_sdf(V, F, cfg(64, engine))
    two = compute_sdf(V, F, dataclasses.replace(cfg(64, engine), workers=2))
    assert two.report["workers"] == 2
    for f in dataclasses.fields(one):
        a, b = getattr(one, f.name), getattr(two, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), f.name


def test_memory_budget_refuses_before_any_work(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(sdfmod, "build_sparse", boom)
    monkeypatch.setattr(sdfmod, "MeshOracle", boom)
    monkeypatch.setattr(sdfmod, "_bake_native", boom)
    V, F = icosphere(2, 0.3, (0.5, 0.5, 0.5))
    with pytest.raises(BakeError) as info:
        compute_sdf(V, F, cfg(512, mem_budget_mb=50), path="ball.obj")
    msg = str(info.value)
    assert msg.startswith("ball.obj: sdf: estimated ") and "exceeds the memory budget 50 MB" in msg
    assert "resolution 512" in msg and info.value.hint


@pytest.mark.parametrize("engine", ENGINES)
def test_memory_estimate_grows_with_resolution_and_covers_the_bunny(engine):
    small = estimate_memory_mb(50_000, 512, area=2.0, engine=engine)
    big = estimate_memory_mb(50_000, 1024, area=2.0, engine=engine)
    assert 2.0 < big / small < 4.5
    V, F = bunny_unit_cube()
    sdf = compute_sdf(V, F, cfg(128, engine))
    assert sdf.report["estimated_bricks"] >= sdf.report["bricks_active"]
    if engine == "native":  # candidate bricks hold the distances before the band test
        assert sdf.report["estimated_bricks"] >= 0.8 * sdf.report["bricks_candidate"]


def test_progress_and_report():
    seen = []
    V, F = box_mesh((0.3, 0.3, 0.3), (0.7, 0.7, 0.7))
    sdf = compute_sdf(V, F, cfg(64, "libigl"), progress=lambda d, t, ph: seen.append((d, t, ph)))
    phases = {ph for _, _, ph in seen}
    assert {"tiles", "bricks", "samples"} <= phases
    assert all(0 <= d <= t for d, t, _ in seen)
    r = sdf.report
    assert r["bricks_active"] == sdf.n_bricks and r["queries"] >= r["samples_unique"] > 0
    assert r["samples_unique"] < 729 * sdf.n_bricks  # shared apron samples queried once


def test_native_progress_and_report():
    seen = []
    V, F = box_mesh((0.3, 0.3, 0.3), (0.7, 0.7, 0.7))
    sdf = compute_sdf(V, F, cfg(64), progress=lambda d, t, ph: seen.append((d, t, ph)))
    assert seen == [(0, 1, "native"), (1, 1, "native")]
    r = sdf.report
    assert r["engine"] == "native" and r["bricks_active"] == sdf.n_bricks > 0
    assert r["bricks_candidate"] >= r["bricks_active"] and r["candidate_pairs"] > 0
    for phase in ("prepare", "bin", "distance", "sign", "far"):
        assert r[f"seconds_{phase}"] >= 0
    assert r["boundary_edges"] == 0 and r["bricks_sign_fallback"] == 0  # closed: crossings only
