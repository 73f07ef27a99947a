"""Stage 1: mesh statistics against closed forms, the canonical frame, and repair outcomes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from meshes import box_mesh, icosphere, open_box, sphere_flipped, sphere_with_hole, triangle_soup

from sdfbake.pipeline.config import RepairConfig
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.frames import canonical_transform, world_from_canonical
from sdfbake.pipeline.meshio import load_mesh, save_ply
from sdfbake.pipeline.repair import (
    is_closed_manifold,
    mesh_stats,
    repair,
    repair_file,
    split_tet_vertices,
    tet_boundary,
)


def _weld(V, F):
    """Merge exactly equal vertices: V (n, 3), F (m, 3) → welded copies."""
    U, inverse = np.unique(V, axis=0, return_inverse=True)
    return U, inverse.reshape(-1)[F]


def _two_boxes_sharing_an_edge():
    V1, F1 = box_mesh((0, 0, 0), (1, 1, 1))
    V2, F2 = box_mesh((1, 1, 0), (2, 2, 1))
    return _weld(np.vstack([V1, V2]), np.vstack([F1, F2 + len(V1)]))


# --- mesh_stats ---------------------------------------------------------------------------------


def test_stats_box_exact():
    s = mesh_stats(*box_mesh((0, 0, 0), (2, 3, 4)))
    assert (s["vertices"], s["faces"], s["components"]) == (8, 12, 1)
    assert s["boundary_edges"] == s["non_manifold_edges"] == s["non_manifold_vertices"] == 0
    assert s["watertight"] and s["orientation_consistent"] and s["degenerate_faces"] == 0
    assert s["volume"] == pytest.approx(24.0, abs=1e-12)
    assert s["area"] == pytest.approx(2 * (6 + 8 + 12), abs=1e-12)
    assert s["bbox"] == [[0, 0, 0], [2, 3, 4]]


def test_stats_open_box():
    s = mesh_stats(*open_box())
    assert s["faces"] == 10 and s["boundary_edges"] == 4 and not s["watertight"]
    assert s["non_manifold_edges"] == 0 and s["orientation_consistent"]


def test_stats_inward_box_has_negative_volume():
    V, F = box_mesh()
    assert mesh_stats(V, F[:, ::-1])["volume"] == pytest.approx(-1.0)


def test_stats_non_manifold_edge_and_vertices():
    s = mesh_stats(*_two_boxes_sharing_an_edge())
    assert s["vertices"] == 14 and s["components"] == 1
    assert s["non_manifold_edges"] == 1 and s["non_manifold_vertices"] == 2
    assert s["boundary_edges"] == 0 and not s["watertight"]


def test_stats_non_manifold_vertex_only():
    V1, F1 = box_mesh((0, 0, 0), (1, 1, 1))
    V2, F2 = box_mesh((1, 1, 1), (2, 2, 2))  # touches the first at one corner
    s = mesh_stats(*_weld(np.vstack([V1, V2]), np.vstack([F1, F2 + 8])))
    assert s["non_manifold_edges"] == 0 and s["non_manifold_vertices"] == 1 and s["watertight"]


def test_stats_flipped_faces_and_degenerate():
    assert not mesh_stats(*sphere_flipped())["orientation_consistent"]
    V, F = box_mesh()
    V = np.vstack([V, [0, 0, 0.5]])  # vertex 8: the midpoint of edge 0–1
    F = np.vstack([F, [[0, 0, 1], [0, 8, 1]]])  # a repeated index; a zero-area sliver
    assert mesh_stats(V, F)["degenerate_faces"] == 2


def test_stats_sphere_volume_close_to_ball():
    s = mesh_stats(*icosphere(4))
    assert 0.99 * 4 / 3 * np.pi < s["volume"] < 4 / 3 * np.pi
    assert 0.99 * 4 * np.pi < s["area"] < 4 * np.pi


def test_stats_boundary_matches_slow_count():
    rng = np.random.default_rng(1)
    V, F = icosphere(2)
    F = F[rng.random(len(F)) < 0.7]
    counts: dict[tuple[int, int], int] = {}
    for f in F.tolist():
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            counts[(min(a, b), max(a, b))] = counts.get((min(a, b), max(a, b)), 0) + 1
    s = mesh_stats(V, F)
    assert s["boundary_edges"] == sum(c == 1 for c in counts.values())
    slow_volume = sum(np.dot(V[a], np.cross(V[b], V[c])) for a, b, c in F) / 6
    assert s["volume"] == pytest.approx(slow_volume)


# --- canonical frame ----------------------------------------------------------------------------


@pytest.mark.parametrize("padding", [0.0, 0.05, 0.2])
def test_canonical_transform_fits_and_round_trips(padding):
    rng = np.random.default_rng(2)
    V = rng.normal(size=(500, 3)) * [100.0, 3.0, 20.0] + [1e4, -50, 7]
    scale, t = canonical_transform(V, padding)
    C = V * scale + t
    assert C.min() >= padding - 1e-12 and C.max() <= 1 - padding + 1e-12
    assert (C.max(axis=0) - C.min(axis=0)).max() == pytest.approx(1 - 2 * padding)
    np.testing.assert_allclose((C.min(axis=0) + C.max(axis=0)) / 2, 0.5, atol=1e-12)
    M = world_from_canonical(scale, t)
    back = (M @ np.c_[C, np.ones(len(C))].T).T[:, :3]
    np.testing.assert_allclose(back, V, rtol=0, atol=1e-9)


# --- repair -------------------------------------------------------------------------------------

CFG = RepairConfig()


def _assert_closed_outward(V, F):
    s = mesh_stats(V, F)
    assert is_closed_manifold(s), s
    assert s["volume"] > 0
    return s


def test_repair_sphere_with_hole():
    V, F = sphere_with_hole()
    assert not mesh_stats(V, F)["watertight"]
    V2, F2, rep = repair(V, F, CFG)
    _assert_closed_outward(V2, F2)
    assert rep.path == "clean" and rep.after["watertight"] and not rep.before["watertight"]


def test_repair_flipped_faces_become_outward():
    V2, F2, rep = repair(*sphere_flipped(0.2), CFG)
    s = _assert_closed_outward(V2, F2)
    ball = 4 / 3 * np.pi * (rep.scale**3)
    assert s["volume"] == pytest.approx(ball, rel=0.03)


def test_repair_orients_each_component_outward():
    Va, Fa = icosphere(2, center=(-2, 0, 0))
    Vb, Fb = icosphere(2, center=(2, 0, 0))
    V, F = np.vstack([Va, Vb]), np.vstack([Fa, Fb[:, ::-1] + len(Va)])  # second one inward
    V2, F2, rep = repair(V, F, CFG)
    s = _assert_closed_outward(V2, F2)
    assert s["components"] == 2 and rep.flipped_components == 1
    assert s["volume"] == pytest.approx(2 * mesh_stats(Va, Fa)["volume"] * rep.scale**3, rel=1e-6)


def test_repair_triangle_soup_is_welded():
    V2, F2, _ = repair(*triangle_soup(*icosphere(2)), CFG)
    assert len(V2) == len(icosphere(2)[0])
    _assert_closed_outward(V2, F2)


def test_repair_output_in_canonical_frame():
    V2, _, rep = repair(*box_mesh((10, 10, 10), (14, 12, 11)), CFG)
    assert V2.min() >= CFG.padding - 1e-9 and V2.max() <= 1 - CFG.padding + 1e-9
    M = np.array(rep.world_from_canonical)
    world = (M @ np.c_[V2, np.ones(len(V2))].T).T[:, :3]
    np.testing.assert_allclose([world.min(axis=0), world.max(axis=0)], [[10, 10, 10], [14, 12, 11]])


def test_repair_without_tetwild_refuses_a_big_hole():
    with pytest.raises(BakeError, match="not watertight"):
        repair(
            *sphere_with_hole(3, 0.7), RepairConfig(max_hole_edges=4, tetwild=False), "holey.obj"
        )


def test_repair_tetwild_wraps_a_big_hole():
    # winding off: this hole is wide enough (the winding number is clear at 98.9 % of the
    # probes) that the winding path's threshold is too close to call
    cfg = RepairConfig(max_hole_edges=4, tetwild_edge_length=0.05, winding=False)
    V2, F2, rep = repair(*sphere_with_hole(3, 0.7), cfg, "holey.obj")
    assert rep.path == "tetwild" and "boundary edges" in rep.reason
    assert not rep.after_clean["watertight"] and "tetwild_s" in rep.timings
    _assert_closed_outward(V2, F2)


def test_repair_tetwild_timeout_is_a_bake_error():
    cfg = RepairConfig(max_hole_edges=4, tetwild_timeout_s=0.2, winding=False)
    with pytest.raises(BakeError, match="timed out"):
        repair(*sphere_with_hole(3, 0.7), cfg, "holey.obj")


def test_tet_boundary_of_tets_touching_at_an_edge_is_manifold():
    # two unit tets sharing only the edge 0–1: the boundary has a non-manifold edge unless split
    V = np.array(
        [[0, 0, 0], [0, 0, 1], [1, 0, 0], [0.5, 1, 0.5], [-1, 0, 0], [-0.5, -1, 0.5]], float
    )
    T = np.array([[0, 1, 2, 3], [0, 1, 4, 5]])
    assert mesh_stats(V, tet_boundary(V, T))["non_manifold_edges"] == 1
    V2, T2 = split_tet_vertices(V, T)
    s = mesh_stats(V2, tet_boundary(V2, T2))
    assert is_closed_manifold(s) and s["components"] == 2 and s["volume"] > 0


@pytest.mark.parametrize("fixture", ["bunny_soup_path", "airplane_path"])
def test_repair_file_sample_meshes(fixture, request, tmp_path):
    src = request.getfixturevalue(fixture)
    out_ply, out_json = tmp_path / "repaired.ply", tmp_path / "repair.json"
    rep = repair_file(src, out_ply, out_json, CFG)
    assert not rep.before["watertight"]
    V, F = load_mesh(out_ply)
    s = _assert_closed_outward(V, F)
    assert s["faces"] == rep.after["faces"]
    meta = json.loads(out_json.read_text())
    assert meta["source"] == str(src) and len(meta["source_sha256"]) == 64
    assert np.array(meta["world_from_canonical"]).shape == (4, 4)
    assert meta["report"]["path"] in ("clean", "tetwild")  # both close after cleaning or wrapping
    assert sorted(p.name for p in tmp_path.iterdir()) == ["repair.json", "repaired.ply"]


def test_save_ply_round_trip(tmp_path):
    V, F = icosphere(1)
    save_ply(tmp_path / "m.ply", V, F)
    V2, F2 = load_mesh(tmp_path / "m.ply")
    np.testing.assert_array_equal(V2, V)
    np.testing.assert_array_equal(F2, F)
