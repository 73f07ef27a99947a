"""Inspection scene: the screenshot is a real picture, and the isosurface sits where the mesh is."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import pyvista as pv
from meshes import icosphere

from sdfbake.pipeline import inspector as insp
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.grid import load_grid
from sdfbake.pipeline.meshio import save_ply
from sdfbake.pipeline.sdf import build_sparse
from sdfbake.pipeline.tile import quantize, write_grid

pv.OFF_SCREEN = True
insp.prefer_headless_window()
RADIUS = 0.3  # canonical
CENTER = np.array([0.5, 0.45, 0.55])


def _torus(p: np.ndarray) -> np.ndarray:
    """A torus (major 0.25, minor 0.1) about the y axis through CENTER: not a sphere, so a
    silhouette from the side tests orientation and axis order."""
    q = p - CENTER
    ring = np.sqrt(q[:, 0] ** 2 + q[:, 2] ** 2) - 0.25
    return np.sqrt(ring**2 + q[:, 1] ** 2) - 0.1


def _torus_mesh(n_major: int = 96, n_minor: int = 48) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n_major, endpoint=False),
                       np.linspace(0, 2 * np.pi, n_minor, endpoint=False), indexing="ij")
    r = 0.25 + 0.1 * np.cos(v)
    V = np.stack([r * np.cos(u), 0.1 * np.sin(v), r * np.sin(u)], axis=-1).reshape(-1, 3) + CENTER
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a = i * n_minor + j
    b = ((i + 1) % n_major) * n_minor + j
    c = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
    d = i * n_minor + (j + 1) % n_minor
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return V, F


def _bake(d: Path, resolution: int, M: np.ndarray) -> None:
    tensors, meta, _ = quantize(build_sparse(_torus, resolution), 8, M)
    write_grid(d / "sdf.safetensors", tensors, meta)


@pytest.fixture(scope="module")
def result_dir(tmp_path_factory) -> Path:
    """A result folder: torus grid (N = 64) in a world frame that is scaled ×2 and shifted."""
    d = tmp_path_factory.mktemp("torus")
    M = np.eye(4)
    M[:3, :3] *= 2.0
    M[:3, 3] = [-1.0, 0.5, 3.0]
    _bake(d, 64, M)
    V, F = _torus_mesh()
    save_ply(d / "repaired.ply", V, F)
    Vs, Fs = icosphere(2, 0.2, CENTER)
    save_ply(d / "original.ply", Vs @ M[:3, :3].T + M[:3, 3], Fs)
    (d / "repair.json").write_text(json.dumps({"world_from_canonical": M.tolist(),
                                               "source": str(d / "original.ply")}))
    return d


def test_screenshot_is_a_picture(result_dir, tmp_path):
    out = insp.inspect(result_dir, screenshot=tmp_path / "shot.png", show_far=True)
    assert out == tmp_path / "shot.png" and out.stat().st_size > 10_000
    from PIL import Image

    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    background = np.median(img.reshape(-1, 3), axis=0)
    differs = np.abs(img - background).sum(axis=-1) > 30
    assert img.std() > 10  # not uniform
    assert 0.05 < differs.mean() < 0.95, differs.mean()
    # the diverging map shows both sides: some clearly red (inside) and clearly blue pixels
    red = (img[..., 0] > img[..., 2] + 60).mean()
    blue = (img[..., 2] > img[..., 0] + 60).mean()
    assert red > 0.002 and blue > 0.01, (red, blue)


def _render(p: pv.Plotter) -> np.ndarray:
    p.render()
    return p.screenshot(return_img=True).astype(int)


def test_screenshot_shows_the_isosurface(result_dir):
    """Of the (cut-away) isosurface's own silhouette, a good part is visible in the whole
    screenshot scene: slices, bricks and box do not hide it. Found by rendering the scene with
    and without the surface, and the surface alone."""
    p = pv.Plotter(off_screen=True, window_size=(320, 240))
    actors = insp.build_scene(p, insp.load_inputs(result_dir), interactive=False)
    iso = actors["isosurface"]
    full = _render(p)
    iso.SetVisibility(False)
    shown = np.abs(full - _render(p)).sum(axis=-1) > 30  # pixels the surface changes
    for a in p.renderer.actors.values():
        a.SetVisibility(a is iso)
    only_surface = _render(p)
    iso.SetVisibility(False)
    alone = np.abs(only_surface - _render(p)).sum(axis=-1) > 30  # the surface's silhouette
    p.close()
    assert alone.mean() > 0.03
    visible = (shown & alone).sum() / alone.sum()
    assert visible > 0.25, visible


def test_legend_swatches_in_their_colours(result_dir):
    """Each layer's checkbox shows the layer's colour: full when shown, a tint when hidden."""
    p = pv.Plotter(off_screen=True, window_size=(400, 300))
    actors = insp.build_scene(p, insp.load_inputs(result_dir), show_far=False, interactive=False)
    img = _render(p)
    p.close()
    height = img.shape[0]
    names = [n for n in ("isosurface", "slices", "bricks", "far", "repaired", "original") if n in actors]
    assert {"isosurface", "far", "repaired"} <= set(names)
    for k, name in enumerate(names):
        targets = actors[name] if isinstance(actors[name], list) else [actors[name]]
        on = bool(targets[0].GetVisibility())
        hex_ = insp.COLORS[name]
        rgb = np.array([int(hex_[i:i + 2], 16) for i in (1, 3, 5)])
        want = rgb if on else np.round(np.array(insp._tint(hex_, insp.OFF_TINT)) * 255)
        y = height - 1 - (10 + k * 30 + 12)  # swatch centre: 24-px boxes every 30 px from the bottom
        got = img[y, 10 + 12]
        assert np.abs(got - want).max() <= 3, (name, on, got, want)
        assert on or np.abs(got - 128).max() > 10  # a hidden layer's swatch is not plain grey


def test_headless_screenshot_prints_no_warnings(result_dir, tmp_path):
    """Without a display, the CLI screenshot writes nothing to stderr but its log lines (VTK's
    X-server warning before it falls back to EGL used to be printed in colour)."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "VTK_DEFAULT_OPENGL_WINDOW")}
    out = tmp_path / "shot.png"
    res = subprocess.run([sys.executable, "-c", "import sys; from sdfbake.pipeline.cli import main; "
                          "sys.exit(main(sys.argv[1:]))", "inspect", str(result_dir), "--screenshot", str(out)],
                         env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert out.stat().st_size > 10_000
    stray = [line for line in res.stderr.splitlines() if not line.startswith("INFO ")]
    assert not stray, res.stderr
    assert "\x1b[" not in res.stderr and "X server" not in res.stderr


def test_window_without_display_says_what_to_do(result_dir, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(BakeError, match="--screenshot"):
        insp.inspect(result_dir)


def test_scene_inputs_in_world(result_dir):
    inputs = insp.load_inputs(result_dir / "sdf.safetensors")
    grid = inputs.grid
    V, _ = inputs.repaired
    # the repaired mesh, mapped to world, lies on the grid's zero set
    assert np.abs(grid.sample(V)).max() < 0.5 * grid.voxel_size
    assert inputs.original is not None and not inputs.notes


def _mask(mesh, camera) -> np.ndarray:
    p = pv.Plotter(off_screen=True, window_size=(200, 160))
    p.background_color = "black"
    p.add_mesh(mesh, color="white", lighting=False)
    p.camera_position = camera
    p.camera.view_angle = 30.0
    img = p.screenshot(return_img=True)
    p.close()
    return img.max(axis=-1) > 128


@pytest.mark.parametrize("per_brick", [False, True], ids=["dense-contour", "per-brick"])
def test_isosurface_where_the_mesh_is(result_dir, monkeypatch, per_brick):
    if per_brick:
        monkeypatch.setattr(insp, "DENSE_MAX_N", 0)
    inputs = insp.load_inputs(result_dir)
    iso = insp.isosurface(inputs.grid)
    mesh = insp._mesh_polydata(inputs.repaired)
    centre = CENTER * 2.0 + [-1.0, 0.5, 3.0]
    for eye in ([0.0, 0.6, 3.0], [3.0, 1.5, 0.5]):  # tilted (a ring) and side on (a band)
        cam = [tuple(centre + eye), tuple(centre), (0.0, 1.0, 0.0)]
        a, b = _mask(iso, cam), _mask(mesh, cam)
        iou = (a & b).sum() / (a | b).sum()
        assert b.mean() > 0.05 and iou > 0.97, (eye, iou)


def test_isosurface_check_can_fail(result_dir):
    """A mesh moved by a few voxels no longer matches: the comparison is sensitive."""
    inputs = insp.load_inputs(result_dir)
    iso = insp.isosurface(inputs.grid)
    V, F = inputs.repaired
    moved = insp._mesh_polydata((V + [0.15, 0.0, 0.0], F))
    centre = CENTER * 2.0 + [-1.0, 0.5, 3.0]
    cam = [tuple(centre + [0.0, 0.6, 3.0]), tuple(centre), (0.0, 1.0, 0.0)]
    a, b = _mask(iso, cam), _mask(moved, cam)
    assert (a & b).sum() / (a | b).sum() < 0.9


@pytest.mark.parametrize("resolution", [64, 80])
def test_far_cells_and_bricks_cover_the_domain(tmp_path, resolution):
    """Stored bricks and far cells tile the domain exactly once (80: the last tile is partial)."""
    _bake(tmp_path, resolution, np.eye(4))
    grid = load_grid(tmp_path / "sdf.safetensors")
    _, size = insp.far_cells(grid)
    n, h = grid.resolution, grid.voxel_size
    volume = size.prod(axis=1).sum() + grid.n_bricks * (8 * h) ** 3
    assert volume == pytest.approx((n * h) ** 3, rel=1e-9)


def test_interactive_scene_builds_and_reads_out(result_dir):
    """The window's scene (plane widgets, checkboxes, hover readout), driven off-screen."""
    inputs = insp.load_inputs(result_dir)
    p = pv.Plotter(off_screen=True, window_size=(400, 300))
    actors = insp.build_scene(p, inputs, interactive=True)
    assert len(actors["slices"]) == 3 and len(p.widgets.plane_widgets) == 3
    buttons = p.widgets.button_widgets
    assert len(buttons) == len([k for k in actors if k in insp.COLORS])
    # the first checkbox is the isosurface's: unticking it hides the layer
    assert actors["isosurface"].GetVisibility()
    buttons[0].GetRepresentation().SetState(0)
    buttons[0].InvokeEvent("StateChangedEvent")
    assert not actors["isosurface"].GetVisibility()
    p.render()
    iren = p.iren.interactor
    iren.SetEventPosition(200, 150)  # the image centre: on the centre slices
    iren.InvokeEvent("MouseMoveEvent")
    text = p.renderer.actors["readout"].GetText(2)
    assert "d = " in text and "voxels" in text, text
    p.close()
