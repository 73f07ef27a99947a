"""The native bake kernel (``_core.bake_sdf``, docs/BAKE.md) against closed forms and libigl.

Every test reads the kernel's stored samples (canonical units, before quantization). Distances
are exact up to the clamp (band + √3 voxels) and a lower bound beyond; signs follow the
generalized winding number (libigl's exact ``winding_number`` is the reference) wherever a
sample is at least half a voxel from the surface.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from meshes import box_mesh, icosphere, triangle_soup

from sdfbake.renderer import _core

igl = pytest.importorskip("igl")

BAND = 3.0
CLAMP = _core.bake_clamp_voxels(BAND)


def bake(V, F, N, **kw):
    return _core.bake_sdf(np.ascontiguousarray(V, np.float64), np.ascontiguousarray(F, np.int64), N,
                          BAND, 8.0, **kw)


def samples(out, N):
    """Canonical positions (n, 3) and stored values (n,) of every stored sample."""
    r = np.arange(9)
    local = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    ijk = out["brick_coord"][:, None, :].astype(np.int64) * 8 + local[None]
    return ijk.reshape(-1, 3) / N, out["brick_values"].reshape(-1).astype(np.float64)


def magnitude_error(v, d, N):
    """|v| must be d where d is within the clamp, and in [clamp, d] beyond it (a lower bound)."""
    a, c = np.abs(v), CLAMP / N
    beyond = np.maximum(np.maximum(c - a, 0), np.maximum(a - d, 0))
    return np.where(d < c * (1 - 1e-6), np.abs(a - d), beyond)


def check_against_libigl(V, F, N, out=None, min_clear_voxels=0.5):
    """Every stored sample: |value| = the exact distance within the clamp, a lower bound of at
    least the clamp beyond (within 1e-6 of the diagonal); its side = libigl's exact winding
    number's wherever the distance is ≥ min_clear voxels."""
    out = bake(V, F, N) if out is None else out
    p, v = samples(out, N)
    d = np.sqrt(igl.point_mesh_squared_distance(p, V, F)[0])
    diag = np.linalg.norm(V.max(0) - V.min(0))
    assert magnitude_error(v, d, N).max() <= 1e-6 * diag
    clear = d >= min_clear_voxels / N
    inside = igl.winding_number(V, F, p[clear]) > 0.5
    wrong = int(((v[clear] < 0) != inside).sum())
    assert wrong == 0, f"{wrong} of {clear.sum()} signs differ from the exact winding number"
    return out, p, v, d


def box_sdf(p, lo, hi):
    c, half = (np.asarray(lo) + hi) / 2, (np.asarray(hi) - lo) / 2
    q = np.abs(p - c) - half
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


# ---- closed forms ------------------------------------------------------------------------------

@pytest.mark.parametrize("lo,hi", [((0.21, 0.26, 0.3), (0.79, 0.7, 0.74)),   # off the lattice
                                   ((0.25, 0.25, 0.25), (0.75, 0.75, 0.75))])  # on it
def test_box_matches_its_closed_form(lo, hi):
    N = 64
    V, F = box_mesh(lo, hi)
    out = bake(V, F, N)
    p, v = samples(out, N)
    truth = box_sdf(p, lo, hi)
    on = np.abs(truth) < 1e-12  # samples on a face: either sign
    assert magnitude_error(v, np.abs(truth), N).max() <= 1e-7
    np.testing.assert_array_equal(np.sign(v[~on]), np.sign(truth[~on]))
    assert np.all(np.abs(v[on]) < 1e-7)


def test_plate_thinner_than_two_voxels_keeps_both_faces():
    """A plate 1.5 voxels thick: both faces' distances and the thin inside survive."""
    N = 64
    lo, hi = (0.2, 0.25, 0.5), (0.8, 0.7, 0.5 + 1.5 / N)
    V, F = box_mesh(lo, hi)
    out = bake(V, F, N)
    p, v = samples(out, N)
    truth = box_sdf(p, lo, hi)
    assert magnitude_error(v, np.abs(truth), N).max() <= 1e-7
    np.testing.assert_array_equal(np.sign(v), np.sign(truth))
    assert (v < 0).sum() > 1000  # the samples on z = 0.5 + 1/N are inside


@pytest.mark.parametrize("hollow", [False, True])
def test_nested_shells(hollow):
    """Two concentric spheres: nested outward shells are solid throughout (w = 2 inside the
    inner one); with the inner one reversed the cavity is outside (w = 0)."""
    N, c, r_out, r_in = 64, np.array([0.5, 0.49, 0.51]), 0.35, 0.2
    Vo, Fo = icosphere(4, r_out, c)
    Vi, Fi = icosphere(4, r_in, c)
    if hollow:
        Fi = Fi[:, ::-1]
    V, F = np.vstack([Vo, Vi]), np.vstack([Fo, Fi + len(Vo)])
    out, p, v, d = check_against_libigl(V, F, N)
    r = np.linalg.norm(p - c, axis=1)
    clear = d > 1.0 / N
    solid = (r < r_out) & ~(hollow & (r < r_in))
    np.testing.assert_array_equal((v < 0)[clear], solid[clear])


def test_sphere_with_a_two_voxel_hole():
    """A hole about two voxels wide: signs follow the exact winding number off the surface, the
    bricks around the hole are signed per sample (their faces have boundary edges)."""
    N, c, r = 64, np.array([0.5, 0.5, 0.5]), 0.35
    V, F = icosphere(5, r, c)
    centroids = V[F].mean(axis=1)
    pole = c + [0, 0, r]
    hole = np.linalg.norm(centroids - pole, axis=1) < 1.0 / N  # a cap 2 voxels across
    assert hole.sum() >= 4
    F = F[~hole]
    out, *_ = check_against_libigl(V, F, N)
    assert out["stats"]["boundary_edges"] > 0
    assert 0 < out["stats"]["bricks_sign_fallback"] < out["stats"]["bricks_active"]


def test_bunny_and_its_unwelded_soup():
    """The real thing (pymeshlab's bunny, 56k faces) at 64³, and the same triangles unwelded:
    welding by position finds no boundary, so both bake the same bytes."""
    from test_sdf import bunny_unit_cube

    V, F = bunny_unit_cube()
    out, *_ = check_against_libigl(V, F, 64)
    Vs, Fs = triangle_soup(V, F)
    soup = bake(Vs, Fs, 64)
    for k in ("tile_child", "tile_value", "node_child", "node_value", "brick_values"):
        assert out[k].tobytes() == soup[k].tobytes(), k


def test_random_soups_against_libigl():
    """Random open triangle soups (every edge a boundary): exact distances, and signs from the
    winding number queried per sample."""
    rng = np.random.default_rng(7)
    for trial in range(3):
        n = 40
        centres = rng.uniform(0.25, 0.75, (n, 1, 3))
        V = (centres + rng.normal(0, 0.06, (n, 3, 3))).reshape(-1, 3)
        F = np.arange(3 * n, dtype=np.int64).reshape(-1, 3)
        out, *_ = check_against_libigl(V, F, 32)
        assert out["stats"]["bricks_sign_fallback"] == out["stats"]["bricks_active"], trial


def test_random_convex_hulls_against_libigl():
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(11)
    for _ in range(3):
        P = rng.normal(0.5, 0.12, (60, 3))
        hull = ConvexHull(P)
        F = hull.simplices.astype(np.int64)
        n = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
        outward = np.einsum("ij,ij->i", n, P[F[:, 0]] - P[hull.vertices].mean(0)) > 0
        F[~outward] = F[~outward][:, ::-1]
        out, *_ = check_against_libigl(P, F, 48)
        assert out["stats"]["bricks_sign_fallback"] == 0


# ---- bad and awkward input ---------------------------------------------------------------------

def test_degenerate_triangles_change_nothing_off_the_surface():
    """Zero-area faces (a repeated vertex, three collinear points, one point) lie on the
    surface: distances are the clean mesh's (to float rounding: a collinear face's two halves
    of an edge round differently), nothing is NaN or inf, and signs off the surface agree."""
    N = 64
    V, F = icosphere(3, 0.3, (0.5, 0.5, 0.5))
    a, b = F[0, 0], F[0, 1]
    mid = len(V)
    V2 = np.vstack([V, (V[a] + V[b]) / 2])
    extra = np.array([[a, a, b], [a, mid, b], [b, b, b], [mid, a, mid]], np.int64)
    clean, dirty = bake(V, F, N), bake(V2, np.vstack([F, extra]), N)
    for k in ("tile_child", "node_child", "brick_coord"):
        np.testing.assert_array_equal(clean[k], dirty[k])
    for k in ("tile_value", "node_value", "brick_values"):
        assert not np.isnan(dirty[k]).any()
    assert np.isfinite(dirty["brick_values"]).all()
    np.testing.assert_allclose(np.abs(clean["brick_values"]), np.abs(dirty["brick_values"]), rtol=0, atol=1e-8)
    clear = np.abs(clean["brick_values"]) >= 0.5 / N
    np.testing.assert_array_equal(np.sign(clean["brick_values"])[clear], np.sign(dirty["brick_values"])[clear])


@pytest.mark.parametrize("scale", [1e-6, 1e6])
def test_tiny_and_huge_meshes_bake_alike_once_fitted(scale):
    """The bake works in the canonical frame: a sphere fitted from micrometres or from
    kilometres gives the same grid as one fitted from unit coordinates (to rounding)."""
    N = 64
    V, F = icosphere(3, 1.0)
    ref_V = (V - V.min(0)) / (V.max(0) - V.min(0)).max() * 0.9 + 0.05
    W = V * scale + 3.7 * scale
    fit = (W - W.min(0)) / (W.max(0) - W.min(0)).max() * 0.9 + 0.05
    assert np.abs(fit - ref_V).max() < 1e-12
    a, b = bake(ref_V, F, N), bake(fit, F, N)
    np.testing.assert_array_equal(a["brick_coord"], b["brick_coord"])
    np.testing.assert_allclose(a["brick_values"], b["brick_values"], atol=1e-9)


def test_bad_arrays_are_refused_in_words():
    V, F = icosphere(1, 0.3, (0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="vertex index"):
        bake(V, np.vstack([F, [[0, 1, len(V)]]]), 32)
    bad = V.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="vertex 3 is not finite"):
        bake(bad, F, 32)
    with pytest.raises(ValueError, match="outside the canonical unit cube"):
        bake(V + 0.6, F, 32)
    with pytest.raises(ValueError, match="multiple of 8"):
        bake(V, F, 60)
    with pytest.raises(TypeError, match="F: expected dtype int64"):
        _core.bake_sdf(V, F.astype(np.int32), 32)


# ---- determinism and the far field ----------------------------------------------------------------

def test_threads_and_simd_paths_give_the_same_bytes():
    from test_sdf import bunny_unit_cube

    V, F = bunny_unit_cube()
    ref = bake(V, F, 96, threads=1, simd="portable")
    runs = [bake(V, F, 96, threads=2), bake(V, F, 96, threads=2, simd="portable")]
    if _core.bake_has_avx2():
        runs.append(bake(V, F, 96, threads=1, simd="avx2"))
    for out in runs:
        for k in ("tile_child", "tile_value", "node_coord", "node_child", "node_value", "brick_coord",
                  "brick_values"):
            assert ref[k].tobytes() == out[k].tobytes(), k
    assert ref["stats"]["simd"] == "portable"


def test_far_field_is_conservative_and_signed():
    """Far bricks and tiles: |value| ≤ the true distance everywhere in them, > band, with the
    side of the winding number; every point within the band lies in a stored brick."""
    from sdfbake.pipeline.sdf import SparseSdf

    N = 256
    V, F = icosphere(4, 0.31, (0.45, 0.52, 0.5))
    out = bake(V, F, N)
    stats = out.pop("stats")
    sdf = SparseSdf(resolution=N, voxel_size=1 / N, band_voxels=BAND, **out)
    p = np.random.default_rng(5).random((20000, 3))
    kind, value = sdf.locate(p)
    d = np.sqrt(igl.point_mesh_squared_distance(p, V, F)[0])
    far = kind > 0
    assert far.sum() > 5000 and stats["tiles_far"] > 0
    assert np.all(np.abs(value[far]) <= d[far])
    assert np.all(np.abs(value[far]) > BAND / N)
    inside = igl.winding_number(V, F, p[far]) > 0.5
    np.testing.assert_array_equal(value[far] < 0, inside)
    assert np.all(kind[d <= BAND / N] == 0)


def test_clamp_is_band_plus_a_cell_diagonal():
    assert math.isclose(CLAMP, BAND + math.sqrt(3))


def test_winding_tree_errors_stay_within_the_bakes_margins():
    """The sign margins of bake.cpp assume β = 3 errs by ≤ 0.03 and β = 8 by ≤ 0.004 (each
    margin is three times that): measured against libigl's exact winding number near the
    bunny's surface and around a sphere's hole, where the dipole field is least accurate."""
    from meshes import sphere_with_hole
    from test_sdf import bunny_unit_cube

    rng = np.random.default_rng(0)
    Vb, Fb = bunny_unit_cube()
    near = Vb[Fb[rng.integers(0, len(Fb), 1500)]].mean(axis=1) + rng.normal(0, 2 / 256, (1500, 3))
    Vh, Fh = sphere_with_hole(4, 0.8)
    for (V, F), P in (((Vb, Fb), np.vstack([rng.random((1000, 3)), near])),
                      ((Vh, Fh), rng.uniform(-1.2, 1.2, (3000, 3)))):
        exact = igl.winding_number(V, F, P)
        assert np.abs(_core.winding_number(V, F, P, 3.0) - exact).max() <= 0.03
        assert np.abs(_core.winding_number(V, F, P, 8.0) - exact).max() <= 0.004
        np.testing.assert_allclose(_core.winding_number(V, F, P[:200], np.inf), exact[:200], atol=1e-12)

def test_samples_beyond_the_clamp_hold_it_and_stay_lipschitz():
    """Beyond the clamp a sample holds the clamp: never above the true distance, and
    neighbouring samples differ by at most their distance (the tracer's steps rely on it)."""
    N = 64
    V, F = icosphere(4, 0.3, (0.5, 0.5, 0.5))
    out = bake(V, F, N)
    p, v = samples(out, N)
    d = np.sqrt(igl.point_mesh_squared_distance(p, V, F)[0])
    beyond = d > CLAMP / N
    assert beyond.sum() > 1000 and np.all(np.abs(v) <= d + 1e-7)  # float32 rounding
    np.testing.assert_allclose(np.abs(v[beyond]), CLAMP / N, rtol=1e-6)
    b = out["brick_values"].astype(np.float64) * N  # voxels
    for axis in (1, 2, 3):
        assert np.abs(np.diff(b, axis=axis)).max() <= 1 + 1e-5
