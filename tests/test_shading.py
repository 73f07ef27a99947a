"""Turntable pictures: ambient occlusion on a sparse field, framing, anti-aliasing, speckle.

Grids come from the product's own bake (native kernel, 8-bit tile stage), so the far field,
the clamp and the quantization are the ones a user's turntable sees.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from meshes import box_mesh, icosphere, notched_box

from sdfbake import load_grid
from sdfbake.pipeline.config import RenderConfig, SdfConfig
from sdfbake.pipeline.frames import canonical_transform, world_from_canonical
from sdfbake.pipeline.sdf import compute_sdf
from sdfbake.pipeline.tile import quantize, write_grid
from sdfbake.renderer.camera import Camera, framed_orbit
from sdfbake.renderer.turntable import FRAME_FILL, render, render_turntable, surface_hull


def bake_grid(V: np.ndarray, F: np.ndarray, n: int, path: Path, bits: int = 8):
    """The sdf and tile stages on a world-space mesh (5% padding), loaded back."""
    s, t = canonical_transform(V, 0.05)
    sparse = compute_sdf(V * s + t, F, SdfConfig(resolution=n))
    tensors, meta, _ = quantize(sparse, bits, world_from_canonical(s, t))
    write_grid(path, tensors, meta)
    return load_grid(path)


def shipped_bunny() -> tuple[np.ndarray, np.ndarray]:
    spec = importlib.util.find_spec("pymeshlab")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("pymeshlab is not installed (its sample bunny.obj is the test mesh)")
    from sdfbake.pipeline.meshio import load_mesh

    return load_mesh(Path(next(iter(spec.submodule_search_locations))) / "tests" / "sample_meshes" / "bunny.obj")


def isolated_outliers(rgb: np.ndarray, mask: np.ndarray, threshold: float = 0.12) -> int:
    """Surface pixels (all 8 neighbours on the surface too) whose grey level is more than
    ``threshold`` from their neighbours' median while the neighbours agree among themselves
    (inter-octile range below ``threshold``): speckle, not an edge or a gradient."""
    g = rgb.mean(axis=-1)
    h, w = g.shape
    m = mask.astype(bool)
    pad, pm = np.pad(g, 1, mode="edge"), np.pad(m, 1)
    ring = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]
    nb = np.stack([pad[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx] for dy, dx in ring])
    nm = np.stack([pm[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx] for dy, dx in ring])
    agree = np.percentile(nb, 87.5, axis=0) - np.percentile(nb, 12.5, axis=0) < threshold
    return int((m & nm.all(axis=0) & agree & (np.abs(g - np.median(nb, axis=0)) > threshold)).sum())


@pytest.fixture(scope="module")
def convex_grids(tmp_path_factory):
    d = tmp_path_factory.mktemp("convex")
    return {"sphere": bake_grid(*icosphere(4), 96, d / "sphere.safetensors"),
            "cube": bake_grid(*box_mesh((-1, -1, -1), (1, 1, 1)), 96, d / "cube.safetensors")}


@pytest.mark.parametrize("name", ["sphere", "cube"])
def test_ambient_occlusion_leaves_convex_shapes_unchanged(convex_grids, name):
    """Nothing can occlude a convex shape: AO on and off agree within 0.02 on every surface
    pixel of every frame, though the field beyond the band holds bounds (the far field, the
    clamp) rather than distances."""
    grid = convex_grids[name]
    for cam in framed_orbit(surface_hull(grid), 6, 20.0, 35.0, 160):
        off, on = render(grid, cam, ao=False), render(grid, cam, ao=True)
        assert np.array_equal(off.mask, on.mask)
        m = off.mask.astype(bool)
        assert m.sum() > 1000 and on.stats["ao_queries"] == 4 * int(m.sum())
        assert np.abs(on.rgb - off.rgb)[m].max() <= 0.02


def test_ambient_occlusion_darkens_the_notch(tmp_path):
    """An L-shaped prism seen into its notch: AO darkens the pixels along the inner corner
    (and nowhere else: every pixel darker by more than 0.02 is within the band of it)."""
    grid = bake_grid(*notched_box(), 96, tmp_path / "notch.safetensors")
    cam = Camera(eye=(3.6, 3.6, 2.6), target=(1.0, 1.0, 0.5), fov_deg=35.0, width=200, height=200)
    off, on = render(grid, cam, ao=False), render(grid, cam, ao=True)
    m = off.mask.astype(bool)
    dark = (off.rgb - on.rgb).max(axis=-1)
    assert (dark[m] > 0.1).sum() >= 50
    origins, dirs = cam.rays()
    hits = origins + off.depth[..., None] * dirs  # world points of the surface pixels
    from_corner = np.hypot(hits[..., 0] - 1.0, hits[..., 1] - 1.0)
    band = float(grid.metadata["band_voxels"]) * grid.voxel_size
    assert from_corner[m & (dark > 0.02)].max() <= band


def test_ambient_occlusion_range_follows_the_band(convex_grids):
    """The AO samples lie within the band: their distances scale with band_voxels."""
    grid = convex_grids["sphere"]
    cam = framed_orbit(surface_hull(grid), 1, 20.0, 35.0, 64)[0]
    r = render(grid, cam, ao=True)
    assert r.stats["ao_queries"] == 4 * int(r.mask.sum())
    with pytest.raises(ValueError, match="ao_range_voxels"):
        from sdfbake.renderer import _core

        _core.render(grid.tensors, grid.resolution, grid.voxel_size, tuple(grid.origin), eye=cam.eye,
                     target=cam.target, ao=True, ao_range_voxels=0.0)


def test_every_frame_of_a_default_turntable_is_filled(tmp_path):
    """A 4 : 1 : 1 bar (the hardest case for a fixed orbit: end-on it is small) spans at least
    70 % of the frame's width or height in every frame of a default turntable, and never
    touches the border; render.json holds the framed cameras."""
    V, F = box_mesh((-2.0, -0.5, -0.5), (2.0, 0.5, 0.5))
    grid = bake_grid(V, F, 96, tmp_path / "bar.safetensors")
    cfg = RenderConfig(size=96)
    report = render_turntable(grid, tmp_path / "tt", cfg, threads=2)
    assert report["frames"] == RenderConfig().frames == 36
    for frame in report["per_frame"]:
        c = frame["camera"]
        cam = Camera(tuple(c["eye"]), tuple(c["target"]), tuple(c["up"]), c["fov_deg"], c["width"], c["height"])
        mask = render(grid, cam).mask.astype(bool)
        ys, xs = np.nonzero(mask)
        span = max(np.ptp(ys) + 1, np.ptp(xs) + 1) / cfg.size
        assert 0.7 <= span <= FRAME_FILL + 0.03, (frame["frame"], span)
        assert ys.min() > 0 and xs.min() > 0 and ys.max() < cfg.size - 1 and xs.max() < cfg.size - 1
    on_disk = json.loads((tmp_path / "tt" / "render.json").read_text())
    assert on_disk["frame_fill"] == FRAME_FILL and on_disk["samples"] == RenderConfig().samples


def test_surface_hull_is_tight(convex_grids):
    """The hull's box is the surface's box to within a voxel (the stored bricks' box is not)."""
    grid = convex_grids["sphere"]
    hull = surface_hull(grid)
    V, _ = icosphere(4)
    h = grid.voxel_size
    assert np.abs(hull.min(axis=0) - V.min(axis=0)).max() <= 1.01 * h
    assert np.abs(hull.max(axis=0) - V.max(axis=0)).max() <= 1.01 * h


@pytest.mark.parametrize("shape,bits", [("sphere", 8), ("notch", 8), ("slab", 16)])
def test_surface_column_extremes_keep_every_hull_vertex(tmp_path, shape, bits):
    """The compiled framing input against numpy on baked grids: every point it returns is a
    sample with |v| ≤ h (codes_in_range, bricks that vary), at most two a lattice column along
    each axis, far fewer than all such samples, and with the same convex hull vertices."""
    from scipy.spatial import ConvexHull

    from sdfbake.pipeline.grid import brick_coords_of, codes_in_range
    from sdfbake.renderer import _core

    meshes = {"sphere": icosphere(4), "notch": notched_box(), "slab": box_mesh((-1, -1, -0.04), (1, 0.7, 0.04))}
    mesh = meshes[shape]
    grid = bake_grid(*mesh, 64, tmp_path / "g.safetensors", bits=bits)
    h, t = grid.voxel_size, grid.tensors
    scale, offset = np.asarray(t["brick_scale"], np.float64), np.asarray(t["brick_offset"], np.float64)
    data = np.asarray(t["brick_data"]).reshape(len(scale), -1)
    bi, si = np.nonzero(codes_in_range(data, offset, scale, -h, h) & (scale > 0)[:, None])
    coords = brick_coords_of(t["node_coord"], t["node_child"], len(scale))
    every = np.unique(8 * coords[bi] + np.stack(np.unravel_index(si, (9, 9, 9)), axis=1), axis=0)
    kept = _core.surface_column_extremes(t, grid.resolution, h, tuple(grid.origin), -h, h).astype(np.int64)
    assert len(kept) < len(every) / 3
    assert {tuple(p) for p in kept} <= {tuple(p) for p in every}
    assert np.array_equal(kept, np.unique(kept, axis=0))  # sorted, no point twice
    for axis in range(3):
        others = np.delete(kept, axis, axis=1)
        assert np.unique(others, axis=0, return_counts=True)[1].max() <= 2
    vertices = {tuple(p) for p in every[ConvexHull(every).vertices]}
    assert vertices == {tuple(p) for p in kept[ConvexHull(kept).vertices]}


def test_surface_column_extremes_memory_follows_the_points():
    """A sparse grid of N = 8192 (one brick far out in a corner): the framing input stays
    within the points' memory — dense (N + 1)² column tables would take 0.5 GB each — and finds
    the brick's samples. Run in a fresh process, so its peak resident size is this call's."""
    import subprocess
    import sys

    code = """
import resource, numpy as np
from sdfbake.renderer import _core
n, t = 8192, 8192 // 64
tc = np.full((t, t, t), -1, np.int32); tc[t - 1, t - 1, t - 1] = 0
nc = np.full((1, 8, 8, 8), -1, np.int32); nc[0, 7, 7, 7] = 0
i, j, k = np.meshgrid(*[np.arange(9)] * 3, indexing="ij")
codes = np.clip(np.sqrt((i - 4.0) ** 2 + (j - 4.0) ** 2 + (k - 4.0) ** 2) * 40, 0, 255).astype(np.uint8)
tensors = {"tile_child": tc, "tile_value": np.full((t, t, t), 10.0, np.float32), "node_child": nc,
           "node_value": np.full((1, 8, 8, 8), 10.0, np.float16), "brick_data": codes[None],
           "brick_offset": np.array([-3.0], np.float32), "brick_scale": np.array([3.0 / 40], np.float32)}
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
pts = _core.surface_column_extremes(tensors, n, 1.0, (0.0, 0.0, 0.0), -1.0, 1.0)
grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
assert len(pts) > 0 and pts.min() >= n - 8 and pts.max() <= n, (len(pts), pts.min(), pts.max())
print(grown)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.split()[-1]) < 100_000  # KiB: well under one dense table


def test_framing_fits_points_exactly():
    """framed_orbit on a point set: the farthest point's image lands on fill exactly
    (perspective, square image), and the image is centred."""
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(300, 3)) * [3.0, 1.0, 0.5] + [10.0, -2.0, 4.0]
    for cam in framed_orbit(pts, 5, 25.0, 40.0, 128, fill=0.8):
        fwd, right, up = cam.basis()
        rel = pts - np.asarray(cam.eye)
        k = np.tan(np.radians(cam.fov_deg) / 2)
        sx, sy = rel @ right / (rel @ fwd * k), rel @ up / (rel @ fwd * k)
        assert max(np.abs(sx).max(), np.abs(sy).max()) == pytest.approx(0.8, abs=1e-6)
        assert abs(sx.max() + sx.min()) < 0.02 or abs(sy.max() + sy.min()) < 0.02


@pytest.fixture(scope="module")
def box_grid(tmp_path_factory):
    return bake_grid(*box_mesh((-1, -1, -1), (1, 1, 1)), 64, tmp_path_factory.mktemp("aa") / "box.safetensors")


def test_antialiasing_changes_only_edge_colours(box_grid):
    """samples = 4 resamples colour only: depth, normals, masks and queries stay the pixel
    centre's; only pixels next to a coverage or shading edge change; bitwise the same for 1
    and 2 threads."""
    cam = Camera(eye=(3.0, 2.2, 4.1), target=(0, 0, 0), fov_deg=35.0, width=128, height=128)
    one = render(box_grid, cam, samples=1, ao=True)
    aa = render(box_grid, cam, samples=4, ao=True, threads=1)
    aa2 = render(box_grid, cam, samples=4, ao=True, threads=2)
    for key in ("depth", "normal", "mask", "queries"):
        assert np.array_equal(getattr(one, key), getattr(aa, key))
    assert np.array_equal(aa.rgb, aa2.rgb)
    changed = np.abs(aa.rgb - one.rgb).max(axis=-1) > 0
    assert 0 < changed.sum() <= aa.stats["aa_pixels"] and aa.stats["aa_queries"] > 0
    m = one.mask.astype(bool)
    pm = np.pad(m, 1, mode="edge")
    coverage_edge = np.zeros_like(m)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            coverage_edge |= pm[1 + dy:129 + dy, 1 + dx:129 + dx] != m
    grey = np.pad(one.rgb.mean(axis=-1), 1, mode="edge")
    shading_edge = np.zeros_like(m)
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        shading_edge |= np.abs(grey[1 + dy:129 + dy, 1 + dx:129 + dx] - grey[1:-1, 1:-1]) > 0.05
    assert not (changed & ~coverage_edge & ~shading_edge).any()
    # the silhouette gets intermediate coverage: mixes of background and face, not just either
    bg = np.array([0.12, 0.12, 0.14])
    sil = changed & coverage_edge
    mixed = np.abs(aa.rgb[sil] - bg).max(axis=-1) > 0.02
    assert mixed.sum() > 20


def comb_mesh() -> tuple[np.ndarray, np.ndarray]:
    """Five thin slabs of rising height one behind another and a ball above them: silhouettes
    over the background and over each other at many depths."""
    parts = [box_mesh((0.3 * i, 0.0, 0.0), (0.3 * i + 0.06, 1.0, 0.6 + 0.1 * i)) for i in range(5)]
    V, F = icosphere(3)
    parts.append((V * 0.35 + [0.6, 1.3, 0.3], F))
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return np.concatenate([v for v, _ in parts]), np.concatenate([f + o for (_, f), o in zip(parts, offsets)])


def test_antialiasing_samples_start_where_the_frustums_proved_them_free(tmp_path, monkeypatch):
    """Anti-aliasing samples start at their pixel's frustum stops (aa_from_frustums, the
    default) instead of the eye: fewer queries, and the same picture — mask, depth, normal and
    queries bitwise, colours within one display level (1/255) of the samples traced from the
    eye but for at most 0.2 % of the resampled pixels: the walk from another start crosses the
    same cells at parameters a few 1e-4 voxel apart (its DDA sums fewer increments), so a hit
    on a cell face may take the other cell's gradient (the trilinear one jumps across faces),
    and a contact within that of a cell face may flip (docs/TRACING.md). A start past a surface
    would lose whole samples. Perspective and orthographic views, 16- and uneven 7-pixel tiles."""
    from functools import partial

    import sdfbake.renderer.turntable as tt

    grid = bake_grid(*comb_mesh(), 96, tmp_path / "comb.safetensors")
    core_render = tt._core.render
    views = list(framed_orbit(surface_hull(grid), 3, 25.0, 40.0, 160))
    c = views[1]
    span = np.linalg.norm(np.subtract(c.eye, c.target))
    views.append(Camera(c.eye, c.target, c.up, width=160, height=160, orthographic=True, ortho_height=0.8 * span))
    queries = {True: 0, False: 0}
    for i, cam in enumerate(views):
        tile = 7 if i == 0 else 16
        out = {}
        for start in (True, False):
            monkeypatch.setattr(tt._core, "render", partial(core_render, aa_from_frustums=start))
            out[start] = render(grid, cam, samples=4, ao=True, tile_size=tile)
            queries[start] += out[start].stats["aa_queries"]
        new, old = out[True], out[False]
        for key in ("mask", "depth", "normal", "queries"):
            assert np.array_equal(getattr(new, key), getattr(old, key)), key
        assert new.stats["aa_pixels"] == old.stats["aa_pixels"] > 500
        levels = 255 * np.abs(new.rgb - old.rgb).max(axis=-1)
        off = int((levels > 1).sum())
        assert off <= 0.002 * new.stats["aa_pixels"], (i, off, levels.max())
        assert levels.mean() < 1e-3
    assert queries[True] < 0.8 * queries[False]


def test_rgb8_is_rgb_rounded_as_numpy_rounds_it(box_grid):
    """The tracer's 8-bit image (asked for) is (clip(rgb, 0, 1) * 255 + 0.5).astype(uint8) of its
    float image, bit for bit, with and without anti-aliasing and for 1 and 2 threads. 90 pixels
    wide: the last 16-pixel tile's rows end in values the sixteen-at-a-time loop leaves over."""
    cam = Camera(eye=(3.0, 2.2, 4.1), target=(0, 0, 0), fov_deg=35.0, width=90, height=70)
    for samples in (1, 4):
        for threads in (1, 2):
            r = render(box_grid, cam, samples=samples, ao=True, threads=threads, rgb8=True)
            assert r.rgb8.dtype == np.uint8 and r.rgb8.shape == r.rgb.shape
            np.testing.assert_array_equal(r.rgb8, (np.clip(r.rgb, 0, 1) * 255 + 0.5).astype(np.uint8))
            assert len(np.unique(r.rgb8)) > 20  # shaded, not one colour
    assert render(box_grid, cam).rgb8 is None  # not asked for


def test_samples_must_be_1_or_4(box_grid):
    cam = Camera(eye=(3.0, 2.2, 4.1), target=(0, 0, 0), width=16, height=16)
    with pytest.raises(ValueError, match="samples must be 1 or 4"):
        render(box_grid, cam, samples=2)


@pytest.mark.parametrize("n", [128, 256])
def test_no_speckle_on_the_bunny(tmp_path, n):
    """The shipped bunny at 128³ and 256³: with the default anti-aliasing, isolated outlier
    pixels (isolated_outliers) stay below 5 per 100k surface pixels over 4 turntable frames,
    and at most a quarter of the one-sample count (grazing hits along occluding contours:
    one sample per pixel lands anywhere from the lit face to the dark rim)."""
    grid = bake_grid(*shipped_bunny(), n, tmp_path / "bunny.safetensors")
    samples = RenderConfig().samples
    surface = speckle = speckle_1spp = 0
    for cam in framed_orbit(surface_hull(grid), 4, 20.0, 35.0, 384):
        aa = render(grid, cam, ao=True, samples=samples)
        one = render(grid, cam, ao=True, samples=1)
        surface += int(aa.mask.sum())
        speckle += isolated_outliers(aa.rgb, aa.mask)
        speckle_1spp += isolated_outliers(one.rgb, one.mask)
    assert speckle <= 5e-5 * surface, (speckle, surface)
    assert speckle <= 0.25 * speckle_1spp, (speckle, speckle_1spp)
