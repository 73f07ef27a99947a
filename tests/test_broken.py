"""Broken meshes without tetrahedralizing: the winding path of repair, open surfaces baked as
thin shells, and validation against the original triangles (issue 18's cases, 64³)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from meshes import flat_square, icosphere, open_box, sphere_with_hole, write_obj

from sdfbake.pipeline import validate as val
from sdfbake.pipeline.config import RepairConfig, SdfConfig, ValidateConfig, _merge, load_config
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.freshness import stage_section
from sdfbake.pipeline.repair import repair, repair_file, winding_ambiguity
from sdfbake.pipeline.sdf import compute_sdf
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
    res = caster.scene.run(origin.astype(np.float32), dirs.astype(np.float32), output=1)
    hit = res["primID"] >= 0
    p = origin[hit] + res["tfar"][hit, None] * dirs[hit]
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


@pytest.mark.parametrize("case", ["flat_square", "open_box", "holey_sphere"])
def test_broken_meshes_bake_render_and_validate(case, tmp_path):
    V, F = {"flat_square": flat_square, "open_box": open_box, "holey_sphere": small_hole_sphere}[case]()
    extra = {"repair": {"max_hole_edges": 0}}  # pymeshlab would close the box's and the sphere's hole
    if case != "holey_sphere":
        extra["sdf"] = {"open_surfaces": "shell"}
    config = load_config(None, _merge(BASE, extra)).to_dict()
    src = write_obj(tmp_path / f"{case}.obj", V, F)
    status = run_chain(case, str(src), tmp_path / case, config, "validate", 2)
    assert status["status"] == "ok", (tmp_path / case / "error.json").read_text()
    d = tmp_path / case
    repair_path = json.loads((d / "repair.json").read_text())["report"]["path"]
    assert repair_path == ("winding" if case == "holey_sphere" else "open")
    v = json.loads((d / "validation.json").read_text())
    assert v["passed"], v["reasons"]
    assert v["shell_thickness_voxels"] == (0.0 if case == "holey_sphere" else 1.5)
    assert v["original_hausdorff"]["mesh_to_zero_voxels"] < 1.0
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
