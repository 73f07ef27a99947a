"""Broken meshes without tetrahedralizing: the winding path of repair, open surfaces baked as
thin shells, and validation against the original triangles (issue 18's cases, 64³)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from meshes import (
    box_mesh,
    double_wall,
    flat_square,
    flip_patches,
    icosphere,
    open_box,
    punch_holes,
    sphere_with_hole,
    triangle_soup,
    wavy_sheet,
    write_obj,
)

from sdfbake.pipeline import validate as val
from sdfbake.pipeline.config import RepairConfig, SdfConfig, ValidateConfig, _merge, load_config
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.freshness import stage_section
from sdfbake.pipeline.repair import cancel_opposite_faces, repair, repair_file, winding_ambiguity
from sdfbake.pipeline.sdf import compute_sdf, unsigned_mesh
from sdfbake.pipeline.stages import run_chain

OPEN = RepairConfig(max_hole_edges=0)  # cleaning leaves every hole open


def small_hole_sphere():
    """A 1280-face sphere with one hole about 5 voxels across at 64³."""
    return sphere_with_hole(4, 0.995)


# ---- repair ------------------------------------------------------------------------------------


def test_winding_ambiguity_closed_sphere_and_open_sheet():
    V, F = icosphere(3, 0.4, (0.5, 0.5, 0.5))
    closed = winding_ambiguity(V, F, 0.01, 4000)
    assert closed["ambiguous"] == 0 and closed["clear_fraction"] == 1.0
    Vs, Fs = flat_square()
    sheet = winding_ambiguity(Vs * 0.8 + 0.1, Fs, 0.01, 4000)
    assert sheet["ambiguous_fraction"] > 0.95  # w ≈ ½ on both sides of a sheet
    again = winding_ambiguity(Vs * 0.8 + 0.1, Fs, 0.01, 4000)
    assert again["ambiguous"] == sheet["ambiguous"]  # seeded


def test_winding_path_keeps_every_face_of_a_holey_sphere(tmp_path):
    V, F = sphere_with_hole(3, 0.9)
    V2, F2, rep = repair(V, F, OPEN, "holey.obj")
    assert rep.path == "winding" and rep.after["boundary_edges"] > 0
    assert len(F2) == len(F)  # nothing re-meshed
    assert rep.winding["clear_fraction"] >= OPEN.winding_min_clear
    assert "tetwild_s" not in rep.timings and "winding number is clear" in rep.reason
    out = repair_file(write_obj(tmp_path / "holey.obj", V, F), tmp_path / "r.ply", tmp_path / "r.json", OPEN)
    meta = json.loads((tmp_path / "r.json").read_text())["report"]
    assert out.path == meta["path"] == "winding" and meta["winding"]["probes"] == OPEN.winding_probes
    assert 0 < meta["timings"]["load_s"] and "load_s" not in rep.timings  # the file's read, by the adapter


def test_ambiguous_open_mesh_still_goes_to_tetwild_or_is_refused():
    with pytest.raises(BakeError, match="winding number is clear at") as e:
        repair(*open_box(), dataclasses.replace(OPEN, tetwild=False), "box.obj")
    assert "sdf.open_surfaces: shell" in e.value.hint


def test_flat_mesh_refused_with_a_hint_or_kept_for_a_shell():
    with pytest.raises(BakeError, match="flat") as e:
        repair(*flat_square(), RepairConfig(), "flat.obj")
    assert "shell" in e.value.hint
    V2, F2, rep = repair(*flat_square(), RepairConfig(), "flat.obj", open_surfaces="shell")
    assert rep.path == "open" and len(F2) == 2  # no cap over the square's rim


def test_open_box_in_shell_mode_is_kept_open():
    V2, F2, rep = repair(*open_box(), OPEN, "box.obj", open_surfaces="shell")
    assert rep.path == "open" and len(F2) == 10 and rep.after["boundary_edges"] == 4


def test_repair_gets_open_surfaces_from_the_sdf_section():
    cfg = {"repair": {"padding": 0.1}, "sdf": {"open_surfaces": "shell"}}
    assert stage_section(cfg, "repair") == {"padding": 0.1, "open_surfaces": "shell"}
    assert stage_section({}, "repair") == {"open_surfaces": "refuse"}
    assert stage_section(cfg, "sdf") == {"open_surfaces": "shell"}


# ---- shell bakes -------------------------------------------------------------------------------


@pytest.mark.parametrize("engine", ["native", "libigl"])
def test_shell_of_a_square_against_its_closed_form(engine):
    V, F, _ = repair(*flat_square(), RepairConfig(), "flat", open_surfaces="shell")
    n, t = 64, 1.5
    cfg = dataclasses.replace(SdfConfig(), resolution=n, engine=engine, workers=1)
    sparse = compute_sdf(V, F, cfg, shell_thickness_voxels=t)
    assert sparse.band_voxels == cfg.band_voxels and sparse.report["shell_thickness_voxels"] == t
    rng = np.random.default_rng(0)
    z = V[0, 2]
    P = np.vstack([rng.random((20000, 3)), np.c_[rng.random((20000, 2)), z + rng.uniform(-0.1, 0.1, 20000)]])
    lo, hi = V[:, :2].min(axis=0), V[:, :2].max(axis=0)
    gap = np.maximum(0, np.maximum(lo - P[:, :2], P[:, :2] - hi))
    d = (np.sqrt((gap**2).sum(axis=1) + (P[:, 2] - z) ** 2) - t / 2 / n) * n  # voxels
    kind, v = sparse.locate(P)
    v = v * n
    band = np.abs(d) <= cfg.band_voxels
    assert (kind[band] == 0).all()  # the stored-brick rule of FORMAT.md holds for the shell
    assert np.abs(v[band] - d[band]).max() < 0.25  # trilinear error at the rim only
    far = kind > 0
    assert (v[far] > cfg.band_voxels).all() and (v[far] <= d[far] + 1e-6).all()  # positive bounds
    assert ((v < 0) == (d < 0))[np.abs(d) > 0.5].all()


# ---- each damaged case against its intact source (64³) -----------------------------------------
#
# The bench's cases (bench/bench_repair.py), smaller: the damaged mesh is repaired and baked as the
# pipeline does; the grid (world frame) is measured against the mesh *before* the damage.

N = 64
PAD = 0.05  # repair.padding's default


def _voxel(V):
    """One voxel at N³ in the mesh's own units, once repair fits it into the cube."""
    return float((V.max(axis=0) - V.min(axis=0)).max()) / (1 - 2 * PAD) / N


def _bake_world(V, F, tmp_path, overrides=None):
    """Repair (the config's defaults, ``overrides`` merged), bake at N³ and quantize to a 16-bit
    grid in the world frame: (grid, repaired faces, report)."""
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.pipeline.tile import quantize, write_grid

    cfg = load_config(None, _merge({"sdf": {"resolution": N, "workers": 1}}, overrides or {}))
    V2, F2, rep = repair(V, F, cfg.repair, "case", cfg.sdf.open_surfaces)
    shell = cfg.sdf.shell_thickness_voxels if rep.path == "open" else 0.0
    sparse = compute_sdf(V2, F2, cfg.sdf, shell_thickness_voxels=shell)
    tensors, meta, _ = quantize(sparse, 16, np.asarray(rep.world_from_canonical))
    write_grid(tmp_path / "g.safetensors", tensors, meta)
    return load_grid(tmp_path / "g.safetensors"), F2, rep


def _sign_errors(grid, V, F, shell_voxels=0.0):
    """(errors, points): the grid's side against the mesh V, F's (w > ½; a shell's |d| < t/2)
    at points 1.5 and 3 voxels off its surface and uniform in the box, more than a voxel from it."""
    import igl

    h = grid.voxel_size
    rng = np.random.default_rng(1)
    on, normal = val.sample_surface(V, F, 5000, rng)
    lo, hi = grid.bounds
    P = np.vstack([on + s * k * h * normal for s in (-1, 1) for k in (1.5, 3.0)]
                  + [lo + rng.random((10000, 3)) * (hi - lo)])
    d = np.sqrt(igl.point_mesh_squared_distance(P, V, F)[0])
    if shell_voxels:
        inside = d < shell_voxels / 2 * h
    else:
        inside = igl.winding_number(np.asarray(V, np.float64), np.asarray(F, np.int64), P) > 0.5
    judged = (d > h) & np.all((P >= lo) & (P <= hi), axis=1)
    return int(((grid.sample(P) < 0) != inside)[judged].sum()), int(judged.sum())


def _hausdorff(grid, V, F):
    return val.zero_set_hausdorff(grid, V, F, 5000, np.random.default_rng(0))


def test_holes_take_the_winding_path_and_close_on_the_intact_surface(tmp_path):
    """Holes 1–6 voxels across: every face kept, the zero set within a voxel of the sphere before
    the holes (the caps' sagitta is r²/2R, a tenth of a voxel) and about a hole's radius from the
    damaged triangles; no sign error against the intact sphere."""
    intact = icosphere(5)
    V, F = punch_holes(*intact, (1, 2, 3, 4, 5, 6), _voxel(intact[0]), np.random.default_rng(18))
    assert len(F) < len(intact[1])
    grid, F2, rep = _bake_world(V, F, tmp_path, {"repair": {"max_hole_edges": 0}})
    assert rep.path == "winding" and len(F2) == len(F)
    to_intact, to_input = _hausdorff(grid, *intact), _hausdorff(grid, V, F)
    assert to_intact["hausdorff_voxels"] < 1.0
    assert to_input["mesh_to_zero_voxels"] < 0.5 and 1.0 < to_input["zero_to_mesh_voxels"] < 4.0
    assert _sign_errors(grid, *intact)[0] == 0


def test_flipped_patches_are_reoriented(tmp_path):
    """20 % of the faces flipped in patches: cleaning orients them back (the damaged mesh's own
    winding number is ~0 behind a patch and 1 in front of it: no reference for the sign)."""
    intact = icosphere(4)
    V, F = flip_patches(*intact, 0.2, 4 * _voxel(intact[0]), np.random.default_rng(18))
    grid, F2, rep = _bake_world(V, F, tmp_path)
    assert rep.path == "clean" and len(F2) == len(F) and rep.after["orientation_consistent"]
    errors, points = _sign_errors(grid, *intact)
    assert errors == 0 and points > 20000
    assert _hausdorff(grid, *intact)["hausdorff_voxels"] < 0.5
    assert _sign_errors(grid, V, F)[0] > 100  # the damaged mesh's own sign is wrong behind patches


def test_soup_is_welded(tmp_path):
    intact = icosphere(4)
    grid, F2, rep = _bake_world(*triangle_soup(*intact), tmp_path)
    assert rep.path == "clean" and len(F2) == len(intact[1]) and rep.after["vertices"] == len(intact[0])
    assert _sign_errors(grid, *intact)[0] == 0 and _hausdorff(grid, *intact)["hausdorff_voxels"] < 0.5


def test_inside_solid_finds_the_faces_of_one_sphere_inside_the_other():
    Va, Fa = icosphere(4)
    Vb, Fb = icosphere(4, center=(0.8, 0.3, 0.0))
    V, F = np.vstack([Va, Vb]), np.vstack([Fa, Fb + len(Va)])
    on, normal = val.sample_surface(V, F, 4000, np.random.default_rng(0))
    inside = val.inside_solid(on, normal, V, F, 0.01)
    da, db = np.linalg.norm(on, axis=1), np.linalg.norm(on - [0.8, 0.3, 0.0], axis=1)
    in_other = (da < 0.99) | (db < 0.99)  # well inside the other sphere
    on_hull = (da > 1.01) | (db > 1.01)  # well outside the other sphere: on the union's boundary
    assert inside[in_other].all() and not inside[on_hull].any()


def test_interpenetrating_parts_are_measured_on_the_union(tmp_path):
    """Two overlapping closed spheres: clean, signed as their union (w = 2 in the overlap counts
    as inside). The faces of one inside the other are not on the union's zero set; the
    Hausdorff distance to the input leaves them out and counts them."""
    Va, Fa = icosphere(4)
    Vb, Fb = icosphere(4, center=(0.8, 0.3, 0.0))
    V, F = np.vstack([Va, Vb]), np.vstack([Fa, Fb + len(Va)])
    grid, F2, rep = _bake_world(V, F, tmp_path)
    assert rep.path == "clean" and len(F2) == len(F)
    hd = _hausdorff(grid, V, F)
    assert hd["hausdorff_voxels"] < 1.0
    assert 0.1 < hd["mesh_points_inside"] / hd["mesh_points"] < 0.4  # ~30 % of the area is inside
    assert _sign_errors(grid, V, F)[0] == 0


def test_cancel_opposite_faces():
    F = np.array([[0, 1, 2], [1, 0, 2], [2, 1, 0], [3, 4, 5], [3, 4, 5], [4, 5, 3], [5, 4, 3]])
    kept, removed = cancel_opposite_faces(F)
    # (0 1 2) once one way, twice the other: one pair cancels; (3 4 5) three times one way,
    # once the other: one pair cancels, two copies stay for the duplicate filter
    assert removed == 4 and len(kept) == 3
    assert sorted(map(tuple, np.sort(kept, axis=1))) == [(0, 1, 2), (3, 4, 5), (3, 4, 5)]
    assert cancel_opposite_faces(box_mesh()[1])[1] == 0


def test_double_sided_sheet_is_a_shell_of_one_side():
    """A wavy sheet given once each way: as a solid it cancels to nothing (refused); as a shell
    one side stays."""
    V, F = wavy_sheet(20)
    two = np.vstack([F, F[:, ::-1]])
    with pytest.raises(BakeError, match="not watertight after cleaning"):
        repair(V, two, RepairConfig(tetwild=False), "two-sided.obj")
    V2, F2, rep = repair(V, two, RepairConfig(), "two-sided.obj", open_surfaces="shell")
    assert rep.path == "open" and len(F2) == len(F)


@pytest.mark.parametrize("n", [12, 24, 60])
def test_a_sheet_of_any_rim_is_a_shell_not_a_capped_solid(n):
    """Shell mode decides "open" before holes are closed: a small sheet (a rim of 48 or 96
    edges, under repair.max_hole_edges) is not capped into a solid. A sphere with small holes
    in shell mode is still a solid (its winding number is clear): the clean or winding path."""
    V, F = wavy_sheet(n)
    V2, F2, rep = repair(V, F, RepairConfig(), "sheet.obj", open_surfaces="shell")
    assert rep.path == "open" and len(F2) == len(F), rep.reason
    assert rep.after["boundary_edges"] == 4 * n and rep.winding["clear_fraction"] < 0.99
    intact = icosphere(5)
    Vs, Fs = punch_holes(*intact, (2, 4), _voxel(intact[0]), np.random.default_rng(18))
    _, _, solid = repair(Vs, Fs, RepairConfig(), "holes.obj", open_surfaces="shell")
    assert solid.path in ("clean", "winding"), solid.reason


def test_double_wall_becomes_the_union_box(tmp_path):
    """Two boxes glued face to face: the shared face, once each way, is an internal wall.
    Cleaning removes both copies (not one, which left the wall inside and a mesh 20 voxels off):
    the 2 × 1 × 1 box, closed, with the intact box's own error at its corners."""
    V, F = double_wall()
    grid, F2, rep = _bake_world(V, F, tmp_path)
    assert rep.path == "clean" and len(F2) == 20 and rep.internal_wall_faces == 4
    assert "4 faces of internal walls removed" in rep.reason
    assert rep.after["watertight"] and rep.after["components"] == 1
    assert rep.after["volume"] / rep.scale**3 == pytest.approx(2.0)
    intact = box_mesh((0, 0, 0), (2, 1, 1))
    assert _sign_errors(grid, *intact)[0] == 0
    assert _hausdorff(grid, *intact)["hausdorff_voxels"] < 1.0  # trilinear at the corners
    hd = _hausdorff(grid, V, F)
    assert hd["hausdorff_voxels"] < 1.0 and hd["mesh_points_inside"] > 0.1 * hd["mesh_points"]


def test_open_sheet_shell_needs_no_sign_queries(tmp_path):
    """A wavy sheet as a shell: baked as the sheet and its reverse, no winding-number query per
    sample, the same unsigned distances as the signed bake, every sign against |d| − t/2 right."""
    from sdfbake.renderer import _core

    V, F = wavy_sheet(60)  # a rim of 240 edges: more than repair.max_hole_edges, left open
    V2, F2, rep = repair(V, F, RepairConfig(), "sheet", open_surfaces="shell")
    assert rep.path == "open" and len(F2) == len(F)
    signed = _core.bake_sdf(V2, F2, N, 3.75, 8.0, 1)
    both = _core.bake_sdf(V2, unsigned_mesh(F2), N, 3.75, 8.0, 1)
    assert signed["stats"]["sample_queries"] > 0 and both["stats"]["sample_queries"] == 0
    assert both["stats"]["boundary_edges"] == 0 and (both["brick_values"] >= 0).all()
    assert np.array_equal(signed["brick_coord"], both["brick_coord"])
    assert np.abs(np.abs(signed["brick_values"]) - both["brick_values"]).max() < 1e-5 / N  # float32 rounding
    grid, _, _ = _bake_world(V, F, tmp_path, {"sdf": {"open_surfaces": "shell"}})
    assert _sign_errors(grid, V, F, 1.5)[0] == 0
    assert _hausdorff(grid, V, F)["hausdorff_voxels"] < 0.75 + 0.5  # t/2 off the sheet


# ---- validation pieces -------------------------------------------------------------------------


def test_offset_surface_of_a_triangle_is_its_exact_offset():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2]])
    OV, OF = val.offset_surface(V, F, 0.1)
    caster = val.ReferenceCaster(OV, OF)
    rng = np.random.default_rng(1)
    target = np.c_[rng.uniform(-0.2, 1.2, (500, 2)), np.zeros(500)]
    origin = target + [0.3, -0.2, 2.0]
    dirs = (target - origin) / np.linalg.norm(target - origin, axis=1, keepdims=True)
    hit, depth, _ = caster.scene.cast(origin.astype(np.float32), dirs.astype(np.float32))
    hit = hit.astype(bool)
    p = origin[hit] + depth[hit, None] * dirs[hit]
    d = np.sqrt(val.exact_signed_distance(p, V, F, 0.0) ** 2)
    assert hit.sum() > 200 and np.abs(d - 0.1).max() < 0.1 * (1 - np.cos(np.pi / 8)) + 1e-4


def _grid_of(V, F, path, n=64, shell=0.0):
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.pipeline.tile import quantize, write_grid

    sparse = compute_sdf(V, F, dataclasses.replace(SdfConfig(), resolution=n, workers=1),
                         shell_thickness_voxels=shell)
    tensors, meta, _ = quantize(sparse, 16, np.eye(4))
    write_grid(path, tensors, meta)
    return load_grid(path)


def test_zero_set_of_a_holey_sphere_against_the_original(tmp_path):
    V, F = small_hole_sphere()
    V2, F2, rep = repair(V, F, OPEN, "holey")
    assert rep.path == "winding"
    grid = _grid_of(V2, F2, tmp_path / "g.safetensors")
    zero = val.zero_set_points(grid)
    assert np.abs(grid.sample(zero)).max() < 1e-3 * grid.voxel_size  # on the zero set
    original = (V * rep.scale + rep.translation, F)  # canonical = world here
    hd = val.zero_set_hausdorff(grid, *original, 4000, np.random.default_rng(0), zero)
    assert hd["mesh_to_zero_voxels"] < 0.5  # every original face lies on the zero set
    assert 1.0 < hd["zero_to_mesh_voxels"] < 4.0  # the cap across the hole: about its radius


# ---- the chain: bake, render, validate -----------------------------------------------------------

BASE = {"sdf": {"resolution": 64}, "render": {"frames": 3, "size": 96}, "tile": {"vdb": False}}


def _interpenetrating():
    Va, Fa = icosphere(3)
    Vb, Fb = icosphere(3, center=(0.8, 0.3, 0.0))
    return np.vstack([Va, Vb]), np.vstack([Fa, Fb + len(Va)])


CHAIN_CASES = {  # mesh, repair path, shell
    "flat_square": (flat_square, "open", True),
    "open_box": (open_box, "open", True),
    "wavy_sheet": (lambda: wavy_sheet(60), "open", True),
    "holey_sphere": (small_hole_sphere, "winding", False),
    "interpenetrating": (_interpenetrating, "clean", False),
    "double_wall": (double_wall, "clean", False),
}


@pytest.mark.parametrize("case", list(CHAIN_CASES))
def test_broken_meshes_bake_render_and_validate(case, tmp_path):
    mesh, path, shell = CHAIN_CASES[case]
    V, F = mesh()
    extra = {"repair": {"max_hole_edges": 0}}  # pymeshlab would close the box's and the sphere's hole
    if shell:
        extra["sdf"] = {"open_surfaces": "shell"}
    config = load_config(None, _merge(BASE, extra)).to_dict()
    src = write_obj(tmp_path / f"{case}.obj", V, F)
    status = run_chain(case, str(src), tmp_path / case, config, "validate", 2)
    assert status["status"] == "ok", (tmp_path / case / "error.json").read_text()
    d = tmp_path / case
    assert json.loads((d / "repair.json").read_text())["report"]["path"] == path
    v = json.loads((d / "validation.json").read_text())
    assert v["passed"], v["reasons"]
    assert v["shell_thickness_voxels"] == (1.5 if shell else 0.0)
    assert v["original_hausdorff"]["mesh_to_zero_voxels"] < 1.0
    inside = v["original_hausdorff"]["mesh_points_inside"]
    assert (inside > 0) == (case in ("interpenetrating", "double_wall"))  # faces inside the solid
    if not shell and case != "holey_sphere":
        assert v["original_hausdorff_voxels"] < 1.0
    from sdfbake.pipeline.workflow import summary_row

    assert float(summary_row(case, src, d)["original_hausdorff_voxels"]) == pytest.approx(
        v["original_hausdorff_voxels"], rel=1e-5)


def test_shell_grid_without_shell_config_is_refused(tmp_path):
    config = load_config(None, _merge(BASE, {"sdf": {"open_surfaces": "shell"}})).to_dict()
    src = write_obj(tmp_path / "flat.obj", *flat_square())
    assert run_chain("flat", str(src), tmp_path / "flat", config, "repair", 1)["status"] == "ok"
    config["sdf"]["open_surfaces"] = "refuse"
    assert run_chain("flat", str(src), tmp_path / "flat", config, "repair", 1)["status"] == "failed"
    err = json.loads((tmp_path / "flat" / "error.json").read_text())
    assert err["stage"] == "repair" and "shell" in err["hint"]


def test_field_check_reports_the_open_rim_apart(tmp_path):
    """Across the cap that closes a hole the signed field jumps from +d to −d, which trilinear
    samples cannot follow: those points are reported apart, not judged."""
    V2, F2, rep = repair(*sphere_with_hole(3, 0.9), OPEN, "holey")
    assert rep.path == "winding"
    grid = _grid_of(V2, F2, tmp_path / "g.safetensors")
    h = grid.voxel_size
    out = val.field_check(grid.sample, V2, F2, np.zeros(3), np.ones(3), h, 3 * h,
                          ValidateConfig(samples=20000), np.random.default_rng(0))
    assert out["field_max_error_voxels"] < 0.5 and out["sign_error_rate"] == 0.0
    assert out["samples_in_band_open"] > 0 and out["field_max_error_open_voxels"] is not None


def test_a_rerun_keeps_the_repair_that_read_open_surfaces(tmp_path):
    """Repair reads sdf.open_surfaces too; its provenance record holds what it ran with, so an
    unchanged rerun finds it current (no repair again), and a changed open_surfaces redoes it."""
    from sdfbake.pipeline import freshness

    V, F = open_box()
    src = write_obj(tmp_path / "box.obj", V, F)
    config = load_config(None, _merge(BASE, {"repair": {"max_hole_edges": 0},
                                             "sdf": {"open_surfaces": "shell"}})).to_dict()
    assert run_chain("box", str(src), tmp_path / "box", config, "repair", 1)["status"] == "ok"
    key = freshness.read_record(tmp_path / "box", "repair")["key"]
    assert freshness.current_stages(tmp_path / "box", config, src) == ["repair"]
    run_chain("box", str(src), tmp_path / "box", config, "repair", 1)
    assert freshness.read_record(tmp_path / "box", "repair")["key"] == key
    refuse = load_config(None, _merge(BASE, {"repair": {"max_hole_edges": 0}})).to_dict()
    assert freshness.current_stages(tmp_path / "box", refuse, src) == []
