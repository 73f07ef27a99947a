"""Validation: independent references (Embree renders, libigl distances) against the baked grid.

Closed forms first (an analytic sphere seen by analytic rays), then the whole adapter on a tiny
result folder, and grids that are deliberately wrong, so every check is shown able to fail.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from meshes import icosphere

from sdfbake.pipeline import validate as val
from sdfbake.pipeline.config import RenderConfig, ValidateConfig
from sdfbake.pipeline.grid import load_grid
from sdfbake.pipeline.meshio import save_ply
from sdfbake.pipeline.sdf import build_sparse
from sdfbake.pipeline.stages import main as stage_main
from sdfbake.pipeline.tile import quantize, write_grid
from sdfbake.pipeline.workflow import summary_row
from sdfbake.renderer.camera import orbit

R = 0.3  # sphere radius, canonical
C = np.array([0.5, 0.5, 0.5])
# world = 2 · canonical + (−1, 0.5, 3): a non-trivial frame, so a missed mapping shows
WFC = np.array([[2.0, 0, 0, -1.0], [0, 2.0, 0, 0.5], [0, 0, 2.0, 3.0], [0, 0, 0, 1.0]])
RENDER = RenderConfig(frames=6, size=96, ambient_occlusion=False)


def _sphere_frame(cam, center, radius) -> val.Frame:
    """Closed-form ray–sphere hit (stable: b² − c with unit directions)."""
    o, d = cam.rays()
    oc = o - center
    b = np.einsum("...i,...i->...", oc, d)
    disc = b * b - (np.einsum("...i,...i->...", oc, oc) - radius * radius)
    hit = disc > 0
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    n = (o + t[..., None] * d - center) / radius
    return val.Frame(hit, np.where(hit, t, np.inf), n)


def _bake_dir(d: Path, grid_radius: float, mesh_radius: float, resolution: int = 64) -> Path:
    """A result folder as the earlier stages leave it: grid of a sphere of ``grid_radius``,
    repaired mesh (canonical) of ``mesh_radius``, repair.json, the original mesh, the turntable."""
    from sdfbake.renderer.turntable import render_turntable

    d.mkdir(parents=True, exist_ok=True)
    sparse = build_sparse(lambda p: np.linalg.norm(p - C, axis=1) - grid_radius, resolution)
    tensors, meta, _ = quantize(sparse, 8, WFC)
    write_grid(d / "sdf.safetensors", tensors, meta)
    V, F = icosphere(4, mesh_radius, C)
    save_ply(d / "repaired.ply", V, F)
    save_ply(d / "original.ply", val.to_world(V, WFC), F)
    (d / "repair.json").write_text(json.dumps({"source": str(d / "original.ply"),
                                               "world_from_canonical": WFC.tolist(),
                                               "report": {"path": "clean"}}))
    (d / "bake.json").write_text(json.dumps({"resolution": resolution, "seconds": {"sdf": 1.0, "tile": 0.1}}))
    render_turntable(d / "sdf.safetensors", d / "turntable", RENDER)
    return d


@pytest.fixture(scope="module")
def good_dir(tmp_path_factory) -> Path:
    return _bake_dir(tmp_path_factory.mktemp("good") / "sphere", R, R)


@pytest.fixture(scope="module")
def wrong_dir(tmp_path_factory) -> Path:
    """The grid of a sphere of radius r validated against a mesh of radius 1.2 r."""
    return _bake_dir(tmp_path_factory.mktemp("wrong") / "sphere", R, 1.2 * R)


# ---- closed forms ----------------------------------------------------------------------------------


def test_embree_reference_matches_closed_form_sphere():
    V, F = icosphere(5, 1.0)
    caster = val.ReferenceCaster(V, F)
    cam = orbit((0, 0, 0), 1.0, 1, size=96)[0]
    ref = caster.render(cam)
    exact = _sphere_frame(cam, np.zeros(3), 1.0)
    _, dirs = cam.rays()
    m, _ = val.compare_frame(exact, ref, dirs, voxel_size=0.01)
    assert m["iou"] > 0.99
    # the icosphere (5 subdivisions) is inside the sphere by at most ~1.2e-3
    assert m["depth_p99_voxels"] < 0.5 and m["normal_p95_deg"] < 2.0
    # normals are oriented toward the camera, whatever the winding
    flipped = caster.render(cam)
    flipped.normal = -flipped.normal
    assert val.compare_frame(ref, flipped, dirs, 0.01)[0]["normal_mean_deg"] < 1e-6


def test_reference_scene_matches_embreex():
    """The C++ caster (Debian's Embree 3) against embreex (Embree 4, its own build and binding):
    the same hit masks and depths, normals to float rounding, any thread count alike."""
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    V, F = icosphere(3, 0.4, (0.1, -0.05, 0.0))
    box = np.array([[x, y, z] for x in (-0.6, 0.6) for y in (-0.6, -0.5) for z in (-0.6, 0.6)])
    Fb = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                   [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]) + len(V)
    V, F = np.vstack([V, box]), np.vstack([F, Fb])
    caster = val.ReferenceCaster(V, F, threads=1)
    caster2 = val.ReferenceCaster(V, F, threads=2)
    scene = rtcs.EmbreeScene()
    mesh = TriangleMesh(scene, V.astype(np.float32), F.astype(np.int32))  # noqa: F841 (kept alive)
    for cam in orbit((0, 0, 0), 0.8, 3, elevation_deg=25.0, size=81):
        o, d = val.camera_rays(cam)
        ref = caster.render(cam, (o, d))
        res = scene.run(o.reshape(-1, 3), d.reshape(-1, 3), output=1)
        hit = (res["primID"] >= 0).reshape(ref.hit.shape)
        assert hit.any() and (~hit).any()
        np.testing.assert_array_equal(ref.hit, hit)
        np.testing.assert_array_equal(ref.depth[hit], res["tfar"].reshape(hit.shape)[hit])
        assert np.isinf(ref.depth[~hit]).all() and (ref.normal[~hit] == 0).all()
        ng = val.orient_toward(res["Ng"].reshape(-1, 3), d.reshape(-1, 3)).reshape(ref.normal.shape)
        assert np.abs(ref.normal[hit] - ng[hit]).max() < 1e-6
        two = caster2.render(cam, (o, d))
        for a, b in ((ref.hit, two.hit), (ref.depth, two.depth), (ref.normal, two.normal)):
            np.testing.assert_array_equal(a, b)


def test_reference_scene_rejects_bad_meshes():
    from sdfbake.renderer import _core

    V, F = icosphere(1, 1.0)
    with pytest.raises(ValueError, match="vertex index out of range"):
        _core.ReferenceScene(V.astype(np.float32), (F + len(V)).astype(np.int32))
    with pytest.raises(TypeError, match="float32"):
        _core.ReferenceScene(V.astype(np.float64), F.astype(np.int32))
    empty = val.ReferenceCaster(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    frame = empty.render(orbit((0, 0, 0), 1.0, 1, size=16)[0])
    assert not frame.hit.any() and np.isinf(frame.depth).all()


def _compare_frame_plain(ours, ref, dirs, voxel_size):
    """compare_frame's metrics written the plain way (orient both, then the angle)."""
    both = ours.hit & ref.hit
    err = np.abs(ours.depth[both].astype(np.float64) - ref.depth[both]) / voxel_size
    cos = np.einsum("ij,ij->i", val.orient_toward(ours.normal[both], dirs[both]),
                    val.orient_toward(ref.normal[both], dirs[both]))
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    return {"iou": both.sum() / (ours.hit | ref.hit).sum(), "depth_mean_voxels": err.mean(),
            "depth_p99_voxels": np.percentile(err, 99), "depth_max_voxels": err.max(),
            "normal_mean_deg": angle.mean(), "normal_p95_deg": np.percentile(angle, 95)}


def test_compare_frame_equals_the_plain_formulas():
    """Unnormalised, flipped and zero normals, float32 and float64 frames: the metrics agree with
    the plain formulas, and the heat map with diff_heatmap of the full error image."""
    rng = np.random.default_rng(3)
    cam = orbit((0, 0, 0), 1.0, 1, size=64)[0]
    _, dirs = cam.rays()
    a = _sphere_frame(cam, np.zeros(3), 1.0)
    b = _sphere_frame(cam, np.array([0.02, 0.0, 0.01]), 1.05)
    a.normal = a.normal * rng.uniform(0.5, 2.0, a.hit.shape)[..., None] * rng.choice([-1, 1], a.hit.shape)[..., None]
    a.normal[rng.random(a.hit.shape) < 0.01] = 0.0
    b = val.Frame(b.hit, b.depth.astype(np.float32), (b.normal * 3).astype(np.float32))
    m, heat = val.compare_frame(a, b, dirs, voxel_size=0.01)
    for key, want in _compare_frame_plain(a, b, dirs, 0.01).items():
        assert m[key] == pytest.approx(want, rel=1e-9, abs=1e-9), key
    both = a.hit & b.hit
    full = np.zeros(both.shape)
    full[both] = np.abs(a.depth[both] - b.depth[both].astype(np.float64)) / 0.01
    np.testing.assert_array_equal(heat, val.diff_heatmap(full, both, a.hit ^ b.hit))


def test_compare_frame_detects_shift_and_scale():
    cam = orbit((0, 0, 0), 1.0, 1, size=96)[0]
    _, dirs = cam.rays()
    base = _sphere_frame(cam, np.zeros(3), 1.0)
    big = _sphere_frame(cam, np.zeros(3), 1.2)
    m, heat = val.compare_frame(big, base, dirs, voxel_size=0.01)
    assert m["iou"] == pytest.approx(1 / 1.2**2, abs=0.03)  # area ratio of the silhouettes
    assert m["depth_max_voxels"] > 15
    assert heat.shape == (96, 96, 3) and heat.dtype == np.uint8
    assert (heat == val.MISMATCH_RGB).all(axis=-1).sum() == (big.hit ^ base.hit).sum()


def test_field_check_against_closed_form():
    V, F = icosphere(5, R, C)
    rng = np.random.default_rng(1)
    cfg = ValidateConfig(samples=4000)
    h = 1 / 64

    def exact(p):
        return np.linalg.norm(p - C, axis=1) - R

    good = val.field_check(exact, V, F, np.zeros(3), np.ones(3), h, 3 * h, cfg, rng)
    assert good["field_max_error_voxels"] < 0.1 and good["sign_errors"] == 0
    assert good["conservative_violations"] == 0 and good["samples_in_band"] > 1000
    # wrong sign everywhere
    flipped = val.field_check(lambda p: -exact(p), V, F, np.zeros(3), np.ones(3), h, 3 * h, cfg, rng)
    assert flipped["sign_error_rate"] > 0.99
    # a far field that overestimates |d| is not conservative
    over = val.field_check(lambda p: 1.5 * exact(p), V, F, np.zeros(3), np.ones(3), h, 3 * h, cfg, rng)
    assert over["conservative_violations"] > 100
    reasons = val.judge({**over, "iou_min": 1.0, "depth_p99_voxels": 0.0}, cfg)
    assert any("overestimate" in r for r in reasons) and any("field error" in r for r in reasons)


def test_reference_distance_on_a_self_overlapping_mesh():
    """Two overlapping closed spheres (winding number 2 where they overlap): the reference keeps
    |d| exact and the sign inside, where igl.signed_distance would scale |d| by w."""
    Va, Fa = icosphere(5, 1.0, (-0.5, 0.0, 0.0))
    Vb, Fb = icosphere(5, 1.0, (0.5, 0.0, 0.0))
    V, F = np.vstack([Va, Vb]), np.vstack([Fa, Fb + len(Va)])
    p = np.array([[0.0, 0.0, 0.0], [-1.2, 0.0, 0.0], [0.0, 0.0, 3.0]])
    expect = [-0.5, -0.3, np.hypot(3.0, 0.5) - 1.0]
    np.testing.assert_allclose(val.exact_signed_distance(p, V, F), expect, atol=2e-3)


def test_mesh_queries_are_libigls_per_call_results_bit_for_bit():
    """One tree a mesh for every query (MeshQueries) returns exactly what libigl's functions
    that rebuild it on each call return."""
    import igl

    V, F = icosphere(3, 0.4)
    V = V + 0.5
    P = np.random.default_rng(3).random((3000, 3))
    q = val.MeshQueries(V, F)
    d2, _, _ = igl.point_mesh_squared_distance(P, V, F.astype(np.int64))
    assert np.array_equal(q.squared_distance(P), d2)
    assert np.array_equal(q.squared_distance(P[:7]), d2[:7])  # the same tree, queried again
    assert np.array_equal(q.fast_winding_number(P), igl.fast_winding_number(V, F.astype(np.int64), P))
    # the exact sum is libigl's parallel reduction: its last bits vary from call to call
    np.testing.assert_allclose(q.winding_number(P[:50]), igl.winding_number(V, F.astype(np.int64), P[:50]),
                               rtol=0, atol=1e-12)
    sd, w = val.signed_distance_and_winding(P, V, F, queries=q)
    sd0, w0 = val.signed_distance_and_winding(P, V, F)
    assert np.array_equal(sd, sd0)
    np.testing.assert_allclose(w, w0, rtol=0, atol=1e-12)


def test_hausdorff_of_known_offset():
    V, F = icosphere(4, 1.0)
    V2, F2 = icosphere(4, 1.1)
    hd = val.sampled_hausdorff(V, F, V2, F2, 2000, np.random.default_rng(0))
    assert hd["hausdorff"] == pytest.approx(0.1, abs=0.01)


def test_repair_hausdorff_of_kept_triangles_is_the_largest_vertex_move():
    """Same triangles: the exact bound max |Δv| (not sampled); ≥ the sampled estimate, and equal
    to it for a uniform scaling of a sphere (every vertex moves by 0.1)."""
    V, F = icosphere(3, 1.0)
    rng = np.random.default_rng(1)
    moved = V + rng.normal(scale=1e-3, size=V.shape)
    hd = val.repair_hausdorff(moved, F, V, F, 2000, rng)
    assert hd["method"] == "same triangles"
    assert hd["hausdorff"] == pytest.approx(np.linalg.norm(moved - V, axis=1).max())
    assert hd["hausdorff"] >= val.sampled_hausdorff(moved, F, V, F, 2000, rng)["hausdorff"]
    assert val.repair_hausdorff(V * 1.1, F, V, F, 2000, rng)["hausdorff"] == pytest.approx(0.1)
    other = val.repair_hausdorff(V, F[::-1], V * 1.1, F, 2000, rng)  # other triangles: sampled
    assert other["method"] == "sampled" and other["hausdorff"] == pytest.approx(0.1, abs=0.01)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_negative_codes_match_the_dequantized_sign(dtype):
    """The zero set's sign test on integer codes is the dequantized values' sign, bricks of
    scale 0 (constant) included."""
    rng = np.random.default_rng(4)
    top = np.iinfo(dtype).max
    codes = rng.integers(0, top + 1, size=(40, 9, 9, 9)).astype(dtype)
    offset = rng.normal(size=40) * 0.5
    scale = np.abs(rng.normal(size=40)) * 2.0 / top
    scale[:3] = 0.0
    offset[1] = -0.25
    offset[4] = -scale[4] * 17  # a code exactly at zero: not negative
    expect = (offset[:, None, None, None] + scale[:, None, None, None] * codes.astype(np.float64)) < 0
    assert np.array_equal(val._negative(codes, offset, scale), expect)


def test_judge_needs_every_number():
    assert any("could not be measured" in r for r in val.judge({}, ValidateConfig()))


def _panel_inputs(rows: int = 2, size: int = 64) -> tuple[list, list, list]:
    grey = np.full((size, size, 3), 90, np.uint8)
    err = np.linspace(0.0, 3.0, size * size).reshape(size, size)
    hit = np.ones((size, size), bool)
    diff = val.diff_heatmap(err, hit, ~hit)
    return [grey] * rows, [grey] * rows, [diff] * rows


def test_panel_has_column_titles():
    ours, refs, diffs = _panel_inputs()
    panel = val.panel_image(ours, refs, diffs, cell=128)
    assert panel.shape[0] == val.PANEL_TITLE_PX + 2 * 128 + 4 + val.PANEL_SCALE_PX
    strip = panel[:val.PANEL_TITLE_PX].astype(int)
    col = panel.shape[1] // 3
    for k in range(3):  # dark text on white above each of the three columns
        ink = (strip[:, k * col:(k + 1) * col].max(axis=-1) < 100).sum()
        assert ink > 40, (k, ink)
    assert (panel[val.PANEL_TITLE_PX + 1, 1] == 90).all()  # the first row starts below the strip


def test_panel_colour_bar_follows_the_heatmap():
    """The bar under the difference column is the heat map's mapping: each of its pixels is the
    colour diff_heatmap gives the depth error at that position of the 0..DIFF_CLIP_VOXELS scale."""
    ours, refs, diffs = _panel_inputs()
    cell = 128
    panel = val.panel_image(ours, refs, diffs, cell=cell).astype(int)
    y = val.PANEL_TITLE_PX + 2 * cell + 4 + 4 + val.PANEL_BAR_PX // 2
    x0 = 2 * (cell + val.PANEL_GAP) + val.PANEL_BAR_PAD
    width = cell - 2 * val.PANEL_BAR_PAD
    bar = panel[y, x0:x0 + width]
    expect = val.diff_scale_bar(width)[0].astype(int)
    assert np.abs(bar - expect).max() <= 2
    # and it spans the map: near-black floor on the left, pale yellow at saturation on the right
    lut_err = np.array([[0.0, val.DIFF_CLIP_VOXELS]])
    ends = val.diff_heatmap(lut_err, np.ones_like(lut_err, bool), np.zeros_like(lut_err, bool))[0].astype(int)
    np.testing.assert_array_equal(bar[0], ends[0])
    np.testing.assert_array_equal(bar[-1], ends[1])
    assert bar[-1].sum() > 3 * 200 and bar[0].sum() < 3 * 80


# ---- the adapter, on real files ----------------------------------------------------------------------


def test_cameras_are_the_turntables(good_dir):
    from sdfbake.renderer.camera import framed_orbit
    from sdfbake.renderer.turntable import FRAME_FILL, surface_hull

    render = json.loads((good_dir / "turntable" / "render.json").read_text())
    cams = val.cameras_from_render_json(render)
    grid = load_grid(good_dir / "sdf.safetensors")
    expect = framed_orbit(surface_hull(grid), RENDER.frames, RENDER.elevation, RENDER.fov, RENDER.size,
                              FRAME_FILL)
    assert len(cams) == RENDER.frames
    for a, e in zip(cams, expect, strict=True):
        np.testing.assert_allclose(a.rays()[1], e.rays()[1], atol=1e-12)


def test_traced_frames_are_the_turntables_exr_frames(tmp_path):
    """Validation traces our frames from the grid with render.json's cameras: the depth, normals
    and masks are those of the turntable's EXR frames, bit for bit."""
    from sdfbake.renderer.turntable import render_turntable

    grid_path = tmp_path / "sdf.safetensors"
    sparse = build_sparse(lambda p: np.linalg.norm(p - C, axis=1) - R, 64)
    tensors, meta, _ = quantize(sparse, 8, WFC)
    write_grid(grid_path, tensors, meta)
    cfg = RenderConfig(frames=3, size=64, outputs=("exr",))
    report = render_turntable(grid_path, tmp_path / "tt", cfg)
    frames = val.TracedFrames(load_grid(grid_path), val.cameras_from_render_json(report), report["mode"])
    for i in range(3):
        exr = val.read_frame_exr(tmp_path / "tt" / f"frame_{i:03d}.exr")
        traced = frames[i]
        assert exr.hit.sum() > 100
        assert np.array_equal(exr.hit, traced.hit) and np.array_equal(exr.depth, traced.depth)
        assert np.array_equal(exr.normal, traced.normal)


def test_the_panel_shows_the_turntables_own_frames(good_dir, tmp_path):
    """The panel's first column is the turntable's PNG when there is one, and the same pixels
    traced again (its shading) when there is none."""
    from sdfbake.pipeline.grid import load_grid

    render = json.loads((good_dir / "turntable" / "render.json").read_text())
    frames = val.TracedFrames(load_grid(good_dir / "sdf.safetensors"), val.cameras_from_render_json(render))
    shading = {"ao": render["ambient_occlusion"], "samples": render["samples"]}
    from_png = val._shaded_frame(good_dir / "turntable", 2, frames, 2, shading)
    traced = val._shaded_frame(tmp_path, 2, frames, 2, shading)  # no PNG there
    assert (good_dir / "turntable" / "frame_002.png").exists()
    assert from_png.dtype == np.uint8 and np.array_equal(from_png, traced)


def test_validation_numbers_do_not_depend_on_threads(good_dir):
    """Frames compared on 1 or 2 threads: the same numbers."""
    one = val.validate_result_dir(good_dir, ValidateConfig(samples=4000), threads=1)
    two = val.validate_result_dir(good_dir, ValidateConfig(samples=4000), threads=2)
    for r in (one, two):
        for key in ("seconds", "seconds_inputs", "threads", "cost_ratio", "seconds_by_phase", "seconds_by_check"):
            r.pop(key)
    assert one == two


def test_good_grid_passes(good_dir):
    r = val.validate_result_dir(good_dir, ValidateConfig(samples=6000))
    assert r["passed"], r["reasons"]
    assert r["iou_min"] > 0.98 and r["depth_p99_voxels"] < 1.0 and r["field_max_error_voxels"] < 0.5
    assert r["repair_hausdorff_voxels"] < 1e-6  # original = repaired mesh here
    # ... so the original's zero-set distances came from the repaired mesh's trees: the same
    # numbers as from the original's own (they differ by at most the vertex moves)
    assert r["original_hausdorff"]["queried_mesh"] == "repaired"
    from sdfbake.pipeline.frames import read_world_from_canonical, to_world
    from sdfbake.pipeline.meshio import load_mesh

    grid = load_grid(good_dir / "sdf.safetensors")
    Vc, Fr = load_mesh(good_dir / "repaired.ply")
    Vr = to_world(Vc, read_world_from_canonical(grid.metadata["world_from_canonical"]))
    Vo, Fo = load_mesh(good_dir / "original.ply")
    own = val.zero_set_hausdorff(grid, Vo, Fo, 3000, np.random.default_rng(1))
    shared = val.zero_set_hausdorff(grid, Vo, Fo, 3000, np.random.default_rng(1),
                                    queries=val.MeshQueries(Vr, Fr))
    for k in ("zero_to_mesh", "mesh_to_zero", "mean_zero_to_mesh", "mean_mesh_to_zero"):
        assert shared[k] == pytest.approx(own[k], rel=1e-9, abs=1e-12)
    assert set(r["seconds_by_phase"]) == {"inputs", "checks", "images"}
    assert sum(r["seconds_by_phase"].values()) <= r["seconds"]
    assert set(r["seconds_by_check"]) == {"frames", "field", "repair_hausdorff", "original_hausdorff"}
    assert max(r["seconds_by_check"].values()) <= r["seconds_by_phase"]["checks"]
    on_disk = json.loads((good_dir / "validation.json").read_text())
    for key in ("iou_min", "depth_p99_voxels", "field_max_error_voxels", "passed", "reasons", "seconds"):
        assert key in on_disk
    assert len(on_disk["per_frame"]) == RENDER.frames
    for i in range(RENDER.frames):
        assert (good_dir / "validation" / f"diff_{i:03d}.png").is_file()
    from PIL import Image

    panel = np.asarray(Image.open(good_dir / "validation" / "panel.png"))
    # the title strip, PANEL_FRAMES rows of three 256-pixel cells with 4-pixel white gaps, the scale strip
    assert panel.shape == (val.PANEL_TITLE_PX + val.PANEL_FRAMES * 260 - 4 + val.PANEL_SCALE_PX, 3 * 256 + 8, 3)
    assert panel.std() > 10
    row = summary_row("sphere", good_dir / "original.ply", good_dir)
    assert row["status"] == "ok" and row["validation"] == "pass"


def test_wrong_grid_fails_and_is_flagged_invalid(wrong_dir):
    """Grid of radius r, mesh of radius 1.2 r: validation fails, the stage itself succeeds."""
    rc = stage_main(["validate", "--out-dir", str(wrong_dir), "--src", str(wrong_dir / "original.ply"),
                   "--cfg", json.dumps({"samples": 6000})])
    assert rc == 0 and not (wrong_dir / "error.json").exists()
    r = json.loads((wrong_dir / "validation.json").read_text())
    assert not r["passed"]
    text = " ".join(r["reasons"])
    assert "IoU" in text and "depth" in text and "field error" in text
    # the silhouette area ratio of the two spheres, seen from outside
    assert r["iou_min"] < 0.85 and r["field_max_error_voxels"] > 0.05 * 2 / (2 / 64) * R
    row = summary_row("sphere", wrong_dir / "original.ply", wrong_dir)
    assert row["status"] == "invalid" and "IoU" in row["reason"] and row["validation"] == "fail"


def test_missing_input_is_a_stage_error(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    assert stage_main(["validate", "--out-dir", str(d), "--src", "x.obj"]) == 1
    err = json.loads((d / "error.json").read_text())
    assert err["stage"] == "validate" and "missing input" in err["message"]


def test_grid_loader_agrees_with_world_frame(good_dir):
    """The repaired mesh mapped by world_from_canonical lies on the grid's zero set."""
    grid = load_grid(good_dir / "sdf.safetensors")
    from sdfbake.pipeline.meshio import load_mesh

    V, _ = load_mesh(good_dir / "repaired.ply")
    assert np.abs(grid.sample(val.to_world(V, grid.world_from_canonical))).max() < 0.2 * grid.voxel_size


@pytest.mark.parametrize("orthographic", [False, True])
def test_camera_rays_are_camera_py_rays(orthographic):
    """The C++ ray generator (validation's reference rays) is camera.py's, to float32 rounding."""
    from sdfbake.renderer.camera import Camera

    cam = Camera((3.0, 1.5, -2.0), (0.2, 0.1, 0.3), (0.0, 1.0, 0.0), 40.0, 48, 32, orthographic, 2.5)
    o, d = val.camera_rays(cam)
    o_ref, d_ref = cam.rays()
    assert o.dtype == np.float32 and o.shape == (32, 48, 3) and d.shape == (32, 48, 3)
    np.testing.assert_allclose(o, o_ref, rtol=0, atol=1e-6 * np.abs(o_ref).max())
    np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-6)


def test_compared_frames_are_evenly_spaced():
    assert val.compared_frames(36, 12) == list(range(0, 36, 3))
    assert val.compared_frames(24, 0) == list(range(24))
    assert val.compared_frames(5, 12) == list(range(5))
    assert val.compared_frames(10, 4) == [0, 2, 5, 7]


def test_a_subset_of_frames_reports_turntable_frame_numbers(tmp_path):
    """validate.frames 3 of a 6-frame turntable: frames 0, 2, 4 compared, named by their
    turntable numbers in validation.json and the diff files."""
    d = _bake_dir(tmp_path / "sphere", R, R)
    r = val.validate_result_dir(d, ValidateConfig(samples=2000, frames=3))
    assert [f["frame"] for f in r["per_frame"]] == [0, 2, 4]
    assert r["iou_min_frame"] in (0, 2, 4)
    assert sorted(p.name for p in (d / "validation").glob("diff_*.png")) == [
        "diff_000.png", "diff_002.png", "diff_004.png"]


def test_the_validation_folder_is_replaced_whole(tmp_path, monkeypatch):
    """A validation of fewer frames leaves none of an earlier one's diffs; one whose checks
    raise leaves the earlier folder as it was, and no temporary folder."""
    d = _bake_dir(tmp_path / "sphere", R, R)
    val.validate_result_dir(d, ValidateConfig(samples=2000, frames=6))
    assert len(list((d / "validation").glob("diff_*.png"))) == 6
    val.validate_result_dir(d, ValidateConfig(samples=2000, frames=2))
    assert sorted(p.name for p in (d / "validation").iterdir()) == ["diff_000.png", "diff_003.png", "panel.png"]
    before = {p.name: p.read_bytes() for p in (d / "validation").iterdir()}

    def broken(*args, **kwargs):
        raise RuntimeError("a check failed")

    monkeypatch.setattr(val, "field_check", broken)
    with pytest.raises(RuntimeError, match="a check failed"):
        val.validate_result_dir(d, ValidateConfig(samples=2000, frames=4), threads=2)
    assert {p.name: p.read_bytes() for p in (d / "validation").iterdir()} == before
    assert [p.name for p in d.iterdir() if p.name.startswith(".")] == []
