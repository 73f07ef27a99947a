"""render_turntable writes every output, atomically, with consistent statistics."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_tracer import SPHERE_R, bake

from sdfbake.pipeline.config import RenderConfig
from sdfbake.renderer.turntable import render_turntable, stored_bounds


@pytest.fixture(scope="module")
def grid():
    return bake(lambda p: np.linalg.norm(p - 0.1, axis=1) - SPHERE_R, 64, bits=8)


def test_turntable_outputs(tmp_path, grid):
    OpenImageIO = pytest.importorskip("OpenImageIO")
    calls = []
    cfg = RenderConfig(frames=4, size=64, mode="frustum", ambient_occlusion=True,
                       outputs=("png", "exr", "sheet", "gif", "heatmap"))
    report = render_turntable(grid, tmp_path, cfg, threads=2, progress=lambda i, n: calls.append((i, n)))
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]
    for i in range(4):
        assert (tmp_path / f"frame_{i:03d}.png").stat().st_size > 0
    for name in ("contact_sheet.png", "turntable.gif", "queries_heatmap.png", "render.json"):
        assert (tmp_path / name).stat().st_size > 0
    assert not list(tmp_path.glob(".*"))  # no temporary files left
    on_disk = json.loads((tmp_path / "render.json").read_text())
    assert on_disk["frames"] == 4 and len(on_disk["per_frame"]) == 4
    assert sum(on_disk["histogram"]) == 4 * 64 * 64
    img = OpenImageIO.ImageInput.open(str(tmp_path / "frame_000.exr"))
    spec = img.spec()
    names = list(spec.channelnames)  # EXR stores channels in its own order: look them up by name
    assert sorted(names) == sorted(["R", "G", "B", "Z", "N.x", "N.y", "N.z", "queries"])
    px = img.read_image(OpenImageIO.FLOAT)
    img.close()
    z = px[..., names.index("Z")]
    assert np.isfinite(z).any() and np.isinf(z).any()
    assert report["means"]["pixel_queries_per_pixel"] > 0
    # the GIF is the sheet's thumbnails (half size), one palette for every frame
    from PIL import Image

    with Image.open(tmp_path / "turntable.gif") as gif:
        assert gif.n_frames == 4 and gif.size == (32, 32)
        palettes = set()
        for k in range(gif.n_frames):
            gif.seek(k)
            palettes.add(bytes(gif.getpalette() or b""))
        assert len(palettes - {b""}) == 1  # frames without a local palette use the global one
        # each GIF frame is its PNG frame halved, within a few levels (one 256-colour palette)
        for k in range(gif.n_frames):
            gif.seek(k)
            with Image.open(tmp_path / f"frame_{k:03d}.png") as png:
                half = np.asarray(png.convert("RGB").reduce(2), np.int16)
            assert np.abs(np.asarray(gif.convert("RGB"), np.int16) - half).mean() < 2.0


def test_default_outputs_and_stale_files(tmp_path, grid):
    """The default outputs (PNG frames, sheet, GIF, heat map: no EXR) and a second render into
    the same folder: frames it does not write, and outputs it was not asked for, are gone."""
    big = RenderConfig(frames=5, size=32, outputs=("png", "exr", "sheet", "gif", "heatmap"))
    render_turntable(grid, tmp_path, big, threads=1)
    assert len(list(tmp_path.glob("frame_*.exr"))) == 5
    render_turntable(grid, tmp_path, RenderConfig(frames=3, size=32), threads=1)
    assert RenderConfig().outputs == ("png", "sheet", "gif", "heatmap")
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "contact_sheet.png", "frame_000.png", "frame_001.png", "frame_002.png", "queries_heatmap.png",
        "render.json", "turntable.gif"]
    render_turntable(grid, tmp_path, RenderConfig(frames=2, size=32, outputs=("png",)), threads=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame_000.png", "frame_001.png", "render.json"]
    with pytest.raises(ValueError, match="render.outputs"):
        render_turntable(grid, tmp_path, RenderConfig(frames=1, size=32, outputs=("tiff",)), threads=1)


def test_heatmap_colours_follow_inferno():
    """The heat map's built-in colour map stays within 8/255 of matplotlib's inferno."""
    matplotlib = pytest.importorskip("matplotlib")
    from sdfbake.renderer.turntable import inferno

    t = np.linspace(0.0, 1.0, 501)
    ref = matplotlib.colormaps["inferno"](t)[:, :3] * 255
    assert np.abs(inferno(t).astype(np.float64) - ref).max() <= 8


def test_stored_bounds_cover_the_sphere(grid):
    lo, hi = stored_bounds(grid)
    assert (lo <= 0.1 - SPHERE_R).all() and (hi >= 0.1 + SPHERE_R).all()


def _images(out):
    return [np.asarray(out[k]).tobytes() for k in ("rgb", "depth", "normal", "mask", "queries")]


def test_trace_cache_gives_the_same_images(grid):
    """A TraceCache (per-brick tables kept across renders) changes nothing in the images: not
    for repeated renders, not when the offset changes (one table per offset), not when the
    cache is handed another grid's arrays (it starts over) — checked bitwise against renders
    without a cache."""
    from test_tracer import render as core_render

    from sdfbake.renderer import _core
    from sdfbake.renderer.camera import orbit

    lo, hi = stored_bounds(grid)
    cams = orbit(0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo)), 3, 20.0, 35.0, 96)
    other = {k: np.array(v, copy=True) for k, v in grid.tensors.items()}
    other["brick_offset"] = other["brick_offset"] + np.float32(0.5 * grid.voxel_size)  # a thinner sphere
    other_grid = type(grid)(**{**vars(grid), "tensors": other})
    cache = _core.TraceCache()
    h = float(grid.voxel_size)
    for g in (grid, other_grid, grid):
        for cam in cams:
            for offset in (0.0, 0.6 * h, -0.4 * h, 0.0):
                plain = core_render(g, cam, offset=offset)
                cached = core_render(g, cam, offset=offset, cache=cache)
                assert plain["mask"].any()
                assert _images(plain) == _images(cached)
    # the thinner sphere really is another surface: a stale cache would have shown it
    a, b = core_render(grid, cams[0]), core_render(other_grid, cams[0])
    assert a["mask"].sum() > b["mask"].sum()


def test_loader_grids_get_a_cache_and_others_do_not(tmp_path, grid):
    """Only the loader's grids (brick tensors over a read-only memory map) get a TraceCache;
    a grid with writeable arrays could change between renders and is traced without one."""
    from test_tile import sphere_sparse, world_matrix

    from sdfbake.pipeline import tile
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.renderer import turntable as tt
    from sdfbake.renderer.camera import orbit

    path = tmp_path / "ball.safetensors"
    tensors, meta, _ = tile.quantize(sphere_sparse(32, (0.5, 0.5, 0.5), 0.3), 8, world_matrix(1.0, (0, 0, 0)),
                                     source_sha256="0" * 64, source_name="ball.obj")
    tile.write_grid(path, tensors, meta)
    loaded = load_grid(path)
    assert not loaded.tensors["brick_data"].flags.writeable
    cache = tt._trace_cache(loaded)
    assert cache is not None and tt._trace_cache(loaded) is cache
    assert tt._trace_cache(grid) is None  # the tests' SimpleNamespace grids
    for name in loaded.tensors:  # every tensor of a loader grid is read-only, decoded ones too
        assert not loaded.tensors[name].flags.writeable, name
    edited = load_grid(path)
    edited.tensors["tile_value"] = np.array(edited.tensors["tile_value"])  # a writeable copy
    assert tt._trace_cache(edited) is None
    lo, hi = stored_bounds(loaded)
    cam = orbit(0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo)), 2, 20.0, 35.0, 64)[1]
    first, second = tt.render(loaded, cam), tt.render(loaded, cam)
    assert first.mask.any() and first.depth.tobytes() == second.depth.tobytes()
