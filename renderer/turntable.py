"""Render baked grids with the compiled sphere tracer: single views and turntables.

:func:`render` is a thin wrapper over ``_core.render`` (zero-copy: the grid's memory-mapped
tensors are borrowed, the GIL is released while tracing). :func:`render_turntable` renders
``cfg.frames`` cameras circling the stored bricks and writes PNG/EXR frames, a contact sheet,
a GIF, a query heat map and ``render.json`` (all atomically).
"""

from __future__ import annotations

import logging
import math
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sdfbake.pipeline.atomic import atomic_path, write_json
from sdfbake.renderer import _core
from sdfbake.renderer.camera import Camera, framed_orbit

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]  # (frames done, frames total)
FRAME_FILL = 0.85  # each turntable frame: the surface spans this much of the width or height

_CACHES: weakref.WeakKeyDictionary[Any, Any] = weakref.WeakKeyDictionary()


def _trace_cache(grid: Any) -> Any:
    """The tracer's per-grid tables and validation (``_core.TraceCache``) for a loader
    :class:`Grid`, whose tensors are views of a read-only memory map and so cannot change while
    it lives; ``None`` (tables rebuilt and arrays checked per render) for any other grid-like
    object, or a Grid with a writeable tensor."""
    from sdfbake.pipeline.grid import Grid

    if not isinstance(grid, Grid):
        return None
    if any(getattr(t, "flags", None) is None or t.flags.writeable for t in grid.tensors.values()):
        return None
    cache = _CACHES.get(grid)
    if cache is None:
        cache = _CACHES[grid] = _core.TraceCache()
    return cache


@dataclass
class RenderResult:
    """One rendered view. Images are (H, W[, 3]), row 0 at the top; depth in world units."""

    rgb: np.ndarray  # (H, W, 3) float32 display values in [0, 1]
    depth: np.ndarray  # (H, W) float32 t along the unit ray; inf where missed
    normal: np.ndarray  # (H, W, 3) float32 world unit normals; 0 where missed
    mask: np.ndarray  # (H, W) uint8, 1 where hit
    queries: np.ndarray  # (H, W) uint32 pixel-level distance queries
    rgb8: np.ndarray | None  # (H, W, 3) uint8 rgb, (clip(rgb, 0, 1) * 255 + 0.5) in float32; None unless asked
    stats: dict[str, Any] = field(default_factory=dict)


def render(
    grid: Any,
    camera: Camera,
    mode: str = "frustum",
    interpolation: str = "trilinear",
    threads: int = 0,
    offset: float = 0.0,
    ao: bool = False,
    tile_size: int = 16,
    over_relaxation: float = 1.3,
    samples: int = 1,
    rgb8: bool = False,
) -> RenderResult:
    """Sphere-trace ``grid`` (a :class:`sdfbake.pipeline.grid.Grid`, or anything with
    ``tensors``, ``resolution``, ``voxel_size``, ``origin``) from ``camera``.

    ``mode`` "frustum" (recursive frustum tracing), "pixel" (one trace per pixel) or "sphere"
    (plain per-pixel sphere tracing, the baseline); ``offset`` (world units) renders the surface
    ``d = offset``; ``threads`` 0 = all cores; ``over_relaxation`` ω ∈ [1, 2]: frustums query ω
    safe steps ahead (docs/TRACING.md). ``ao`` darkens by ambient occlusion sampled within the
    grid's band (``band_voxels`` of its metadata, 3 when it has none): beyond it the stored
    values are lower bounds. ``samples`` 4 anti-aliases: pixels on a coverage or shading edge
    of the one-sample image get four rotated-grid samples (``rgb`` only; depth, normal, mask
    and queries stay the pixel centre's). ``rgb8`` also returns the colours rounded to 8 bits
    (what the PNG frames hold). The image is bitwise independent of ``threads``.
    Loader grids keep the tracer's per-brick tables across renders (``_core.TraceCache``).

    Example
    -------
    >>> from sdfbake.renderer.camera import Camera  # doctest: +SKIP
    >>> r = render(load_grid("sdf.safetensors"), Camera((0, 0, 3), (0, 0, 0)))  # doctest: +SKIP
    >>> r.stats["pixel_queries_per_pixel"]  # doctest: +SKIP
    """
    from sdfbake.pipeline.grid import band_voxels

    out = _core.render(
        grid.tensors, int(grid.resolution), float(grid.voxel_size),
        tuple(float(v) for v in np.asarray(grid.origin, dtype=np.float64)),
        eye=tuple(map(float, camera.eye)), target=tuple(map(float, camera.target)),
        up=tuple(map(float, camera.up)), fov_deg=float(camera.fov_deg), width=int(camera.width),
        height=int(camera.height), orthographic=bool(camera.orthographic),
        ortho_height=float(camera.ortho_height), mode=mode, interpolation=interpolation,
        threads=int(threads), offset=float(offset), ao=bool(ao),
        ao_range_voxels=band_voxels(grid), samples=int(samples), tile_size=int(tile_size),
        over_relaxation=float(over_relaxation), cache=_trace_cache(grid), rgb8=bool(rgb8),
    )
    pixels = camera.width * camera.height
    wall = float(out["wall_s"])
    stats = {
        "mode": mode,
        "width": camera.width,
        "height": camera.height,
        "frustum_queries": int(out["frustum_queries"]),
        "pixel_queries": int(out["pixel_queries"]),
        "ao_queries": int(out["ao_queries"]),
        "aa_pixels": int(out["aa_pixels"]),
        "aa_queries": int(out["aa_queries"]),
        "frustums": int(out["frustums"]),
        "cell_steps": int(out["cell_steps"]),
        "hits": int(out["hits"]),
        "frustum_queries_per_pixel": out["frustum_queries"] / pixels,
        "pixel_queries_per_pixel": out["pixel_queries"] / pixels,
        "total_queries_per_pixel": (out["frustum_queries"] + out["pixel_queries"]) / pixels,
        "cell_steps_per_pixel": out["cell_steps"] / pixels,
        "histogram": out["histogram"].tolist(),
        "wall_s": wall,
        "mrays_per_s": pixels / wall / 1e6 if wall > 0 else math.inf,
    }
    return RenderResult(out["rgb"], out["depth"], out["normal"], out["mask"], out["queries"], out["rgb8"], stats)


def stored_bounds(grid: Any) -> tuple[np.ndarray, np.ndarray]:
    """World-space (min, max) of the stored bricks (the whole domain if there are none)."""
    h, origin, n = float(grid.voxel_size), np.asarray(grid.origin, np.float64), int(grid.resolution)
    t = grid.tensors
    node_child = np.asarray(t["node_child"])
    node_coord = np.asarray(t["node_coord"])
    idx = np.argwhere(node_child >= 0)  # (k, 4): node, bx, by, bz (local)
    if len(idx) == 0:
        return origin, origin + n * h
    bricks = node_coord[idx[:, 0]] * 8 + idx[:, 1:]
    lo = origin + h * 8 * bricks.min(axis=0)
    hi = origin + h * 8 * (bricks.max(axis=0) + 1)
    return lo, hi


def surface_hull(grid: Any) -> np.ndarray:
    """(k, 3) world points whose convex hull holds the grid's surface to within a voxel: the
    convex hull's vertices (in lattice order) of the lattice samples within one voxel of it
    (|v| ≤ h, every stored brick that varies). ``_core.surface_column_extremes`` hands over only
    the lowest and highest of them along each lattice column, axis after axis — a point between
    two others of its column is no hull vertex — so Qhull takes a few thousand points. The
    stored bricks' box corners when fewer than four are left."""
    from scipy.spatial import ConvexHull, QhullError

    h, origin = float(grid.voxel_size), np.asarray(grid.origin, np.float64)
    lattice = _core.surface_column_extremes(grid.tensors, int(grid.resolution), h,
                                            tuple(map(float, origin)), -h, h)
    if len(lattice) < 4:
        lo, hi = stored_bounds(grid)
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pts = origin + h * lattice.astype(np.float64)
    try:
        return pts[np.sort(ConvexHull(pts).vertices)]
    except QhullError:  # flat (a single plane of samples): every point may be extreme
        return pts


OUTPUTS = ("png", "exr", "sheet", "gif", "heatmap")
EXR_CHANNELS = ("R", "G", "B", "Z", "N.x", "N.y", "N.z", "queries")


PNG_FILTER_UP = 32  # libpng's PNG_FILTER_UP: each row less the one above


def write_png(path: Path, rgb_u8: np.ndarray) -> None:
    """(H, W, 3) uint8 as an 8-bit RGB PNG through OpenImageIO: zlib level 1 and the "up" filter
    on every row, 1.9× faster than Pillow at its level 1 for as many bytes (a 512² frame: 6.2
    against 11.7 ms, 145 against 147 KiB)."""
    import OpenImageIO as oiio

    h, w, c = rgb_u8.shape
    spec = oiio.ImageSpec(w, h, c, oiio.UINT8)
    spec.attribute("png:compressionLevel", 1)
    spec.attribute("png:filter", PNG_FILTER_UP)
    _write_image(path, spec, rgb_u8, "PNG")


def _exr(path: Path, r: RenderResult, compression: str) -> None:
    """Every channel float32 (EXR_CHANNELS): depth must keep float precision, and per-channel
    half types cost more in OpenImageIO's conversion than they save (bench/results/turntable.md)."""
    import OpenImageIO as oiio

    h, w = r.depth.shape
    pixels = np.concatenate(
        [r.rgb, r.depth[..., None], r.normal, r.queries[..., None].astype(np.float32)], axis=-1
    ).astype(np.float32)
    spec = oiio.ImageSpec(w, h, len(EXR_CHANNELS), oiio.FLOAT)
    spec.channelnames = EXR_CHANNELS
    spec.attribute("compression", compression)
    _write_image(path, spec, pixels, "EXR")


def _write_image(path: Path, spec: Any, pixels: np.ndarray, kind: str) -> None:
    """``pixels`` to ``path`` through OpenImageIO with ``spec``, atomically; OSError naming the
    file when OpenImageIO cannot."""
    import OpenImageIO as oiio

    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise OSError(f"{path}: OpenImageIO cannot write {kind}: {oiio.geterror()}")
        try:
            if not out.open(str(tmp), spec) or not out.write_image(np.ascontiguousarray(pixels)):
                raise OSError(f"{path}: OpenImageIO failed: {out.geterror()}")
        finally:
            out.close()


# Matplotlib's "inferno" at 17 knots, linearly interpolated (within 7/255 of it): the heat
# map without importing matplotlib (0.5–0.8 s per process).
_INFERNO = np.array([
    [0, 0, 4], [11, 7, 36], [33, 12, 74], [61, 9, 101], [87, 16, 110], [113, 25, 110],
    [138, 34, 106], [163, 44, 97], [188, 55, 84], [210, 70, 68], [228, 90, 49], [241, 115, 29],
    [249, 142, 9], [252, 172, 17], [249, 203, 53], [242, 234, 105], [252, 255, 164],
], np.float64)


def inferno(t: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colours of t in [0, 1] (clipped)."""
    t = np.clip(np.asarray(t, np.float64), 0.0, 1.0)
    knots = np.linspace(0.0, 1.0, len(_INFERNO))
    return np.stack([np.interp(t, knots, _INFERNO[:, c]) + 0.5 for c in range(3)], axis=-1).astype(np.uint8)


def _heatmap(path: Path, queries: np.ndarray, title: str) -> None:
    """The query counts in inferno, a colour bar with ticks, and a title (drawn with Pillow)."""
    from PIL import Image, ImageDraw, ImageFont

    vmax = max(8.0, float(np.percentile(queries, 99.5)))
    h, w = queries.shape
    bar_w, pad, top = 16, 10, 24
    img = Image.new("RGB", (w + 3 * pad + bar_w + 40, h + top + pad), (255, 255, 255))
    img.paste(Image.fromarray(inferno(queries / vmax)), (pad, top))
    ramp = np.linspace(1.0, 0.0, h)[:, None].repeat(bar_w, axis=1)
    x_bar = w + 2 * pad
    img.paste(Image.fromarray(inferno(ramp)), (x_bar, top))
    draw = ImageDraw.Draw(img)
    try:
        font = ImageFont.load_default(size=12)
    except TypeError:  # Pillow without FreeType sizes
        font = ImageFont.load_default()
    draw.text((pad, top / 2), title, fill=(0, 0, 0), font=font, anchor="lm")
    for v in np.linspace(0.0, vmax, 5):
        y = top + (1.0 - v / vmax) * (h - 1)
        draw.line([(x_bar + bar_w, y), (x_bar + bar_w + 3, y)], fill=(0, 0, 0))
        label = f"{v:.0f}+" if v >= vmax else f"{v:.0f}"
        draw.text((x_bar + bar_w + 5, y), label, fill=(0, 0, 0), font=font, anchor="lm")
    write_png(path, np.asarray(img))


def render_turntable(
    grid_or_path: Any,
    out_dir: str | Path,
    cfg: Any,
    mode: str | None = None,
    threads: int = 0,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Render a turntable of a grid and write it to ``out_dir``.

    Parameters
    ----------
    grid_or_path : Grid or path
        A loaded grid or a grid file (``.safetensors`` / ``.vdb``, via ``sdfbake.load_grid``).
    out_dir : path
        Receives, by ``cfg.outputs``: ``frame_%03d.png`` ("png"), ``frame_%03d.exr`` ("exr":
        channels EXR_CHANNELS, float32, ``cfg.exr_compression``), ``contact_sheet.png``
        ("sheet"), ``turntable.gif`` ("gif": the sheet's thumbnails, one palette),
        ``queries_heatmap.png`` ("heatmap", frame 0), and always ``render.json`` (cameras,
        per-frame stats, means, histogram, timings). Frames of an earlier render that this one
        does not write are removed, so the folder holds one turntable.
    cfg : sdfbake.pipeline.config.RenderConfig
        frames, size, elevation, fov, mode, ambient_occlusion, samples, outputs,
        exr_compression. Each frame is framed on its own (:func:`framed_orbit` on
        :func:`surface_hull`): the surface spans ``FRAME_FILL`` of the frame's width or height,
        whichever binds.
    mode : "frustum" | "pixel" | None
        Overrides ``cfg.mode``.
    threads : int
        Tracer threads, 0 = all cores. Frames are encoded on two more threads (Pillow and
        OpenImageIO release the GIL): EXR frames and the thumbnails while the next frame is
        traced; PNG frames too, unless the GIF is written, when they wait for the end of tracing
        and fill the other thread beside the GIF's palette search.
    progress : callable(done, total), optional
        Called after each frame.

    Returns
    -------
    dict : the content of ``render.json``.
    """
    from concurrent.futures import ThreadPoolExecutor

    from sdfbake import load_grid

    t_start = time.perf_counter()
    grid = load_grid(grid_or_path) if isinstance(grid_or_path, (str, Path)) else grid_or_path
    outputs = tuple(getattr(cfg, "outputs", ("png", "sheet", "gif", "heatmap")))
    unknown = sorted(set(outputs) - set(OUTPUTS))
    if unknown:
        raise ValueError(f"render.outputs: unknown {unknown} (choose from {', '.join(OUTPUTS)})")
    compression = str(getattr(cfg, "exr_compression", "zip"))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mode = mode or cfg.mode
    hull = surface_hull(grid)
    lo, hi = hull.min(axis=0), hull.max(axis=0)
    center = 0.5 * (lo + hi)
    radius = float(np.sqrt(((hull - center) ** 2).sum(axis=1).max()))
    cams = framed_orbit(hull, int(cfg.frames), cfg.elevation, cfg.fov, int(cfg.size), FRAME_FILL)
    t_framed = time.perf_counter()
    frames, thumbs, held, pending = [], [], [], []
    heat = None
    encode_s = 0.0
    hold_png = "png" in outputs and "gif" in outputs
    with ThreadPoolExecutor(2) as pool:
        for i, cam in enumerate(cams):
            r = render(grid, cam, mode=mode, threads=threads, ao=bool(cfg.ambient_occlusion),
                       samples=int(cfg.samples), rgb8=True)
            rgb = r.rgb8
            if "png" in outputs and not hold_png:
                pending.append(pool.submit(write_png, out_dir / f"frame_{i:03d}.png", rgb))
            if "exr" in outputs:
                pending.append(pool.submit(_exr, out_dir / f"frame_{i:03d}.exr", r, compression))
            if hold_png:
                held.append(rgb)
            if "sheet" in outputs or "gif" in outputs:
                thumbs.append(pool.submit(_thumbnail, rgb))
            if heat is None:
                heat = r.queries
            frames.append({"frame": i, "camera": {"eye": list(cam.eye), "target": list(cam.target),
                                                    "up": list(cam.up), "fov_deg": cam.fov_deg,
                                                    "width": cam.width, "height": cam.height},
                           "stats": r.stats})
            log.info("render: frame %d/%d: %.1f ms, %.2f pixel + %.2f frustum queries/pixel",
                     i + 1, len(cams), 1e3 * r.stats["wall_s"], r.stats["pixel_queries_per_pixel"],
                     r.stats["frustum_queries_per_pixel"])
            if progress is not None:
                progress(i + 1, len(cams))
        t_traced = time.perf_counter()
        if thumbs:
            # the GIF's palette search is the longest task: the sheet's PNG goes to the other thread
            th = [f.result() for f in thumbs]
            sheet = _contact_sheet(th)
            if "gif" in outputs:
                pending.append(pool.submit(_gif, out_dir / "turntable.gif", th, sheet))
            if "sheet" in outputs:
                pending.append(pool.submit(write_png, out_dir / "contact_sheet.png", np.asarray(sheet)))
        if heat is not None and "heatmap" in outputs:
            pending.append(pool.submit(_heatmap, out_dir / "queries_heatmap.png", heat,
                                       f"pixel-level queries, frame 0 ({mode})"))
        pending += [pool.submit(write_png, out_dir / f"frame_{i:03d}.png", rgb) for i, rgb in enumerate(held)]
        for f in pending:
            f.result()  # re-raises an encoder's error
        encode_s = time.perf_counter() - t_traced
    _remove_stale(out_dir, len(cams), outputs)
    hist = np.sum([f["stats"]["histogram"] for f in frames], axis=0) if frames else np.zeros(0)

    def mean(key: str) -> float:
        return float(np.mean([f["stats"][key] for f in frames])) if frames else 0.0

    report = {
        "mode": mode,
        "frames": len(frames),
        "size": int(cfg.size),
        "samples": int(cfg.samples),
        "ambient_occlusion": bool(cfg.ambient_occlusion),
        "outputs": list(outputs),
        "exr_compression": compression,
        "frame_fill": FRAME_FILL,
        "threads": threads,
        "grid": {"resolution": int(grid.resolution), "voxel_size": float(grid.voxel_size),
                 "origin": np.asarray(grid.origin, np.float64).tolist()},
        "bounds": {"lo": lo.tolist(), "hi": hi.tolist(), "center": center.tolist(), "radius": radius},
        "means": {k: mean(k) for k in ("frustum_queries_per_pixel", "pixel_queries_per_pixel",
                                       "total_queries_per_pixel", "wall_s", "mrays_per_s")},
        "histogram": hist.tolist(),
        "render_seconds": float(sum(f["stats"]["wall_s"] for f in frames)),
        "seconds_framing": t_framed - t_start,
        "seconds_encoding_after_tracing": encode_s,
        "total_seconds": time.perf_counter() - t_start,
        "per_frame": frames,
    }
    write_json(out_dir / "render.json", report)
    return report


def _remove_stale(out_dir: Path, frames: int, outputs: tuple[str, ...]) -> None:
    """Delete what an earlier render left that this one did not write: frames beyond
    ``frames``, and the files of outputs not asked for."""
    import re

    pattern = re.compile(r"frame_(\d{3,})\.(png|exr)")
    for p in out_dir.iterdir():
        m = pattern.fullmatch(p.name)
        if m and (int(m.group(1)) >= frames or m.group(2) not in outputs):
            p.unlink()
    for name, key in (("contact_sheet.png", "sheet"), ("turntable.gif", "gif"), ("queries_heatmap.png", "heatmap")):
        if key not in outputs and (out_dir / name).exists():
            (out_dir / name).unlink()


def _thumbnail(rgb: np.ndarray) -> Any:
    """A frame at half size (a Pillow image; Pillow releases the GIL while it reduces)."""
    from PIL import Image

    return Image.fromarray(rgb).reduce(2) if min(rgb.shape[:2]) >= 2 else Image.fromarray(rgb)


def _contact_sheet(th: list[Any]) -> Any:
    """The contact sheet of the thumbnails ``th`` (Pillow images), ⌈√n⌉ columns."""
    from PIL import Image

    cols = math.ceil(math.sqrt(len(th)))
    rows = math.ceil(len(th) / cols)
    w, h = th[0].size
    sheet = Image.new("RGB", (cols * w, rows * h))
    for i, im in enumerate(th):
        sheet.paste(im, ((i % cols) * w, (i // cols) * h))
    return sheet


def _gif(path: Path, th: list[Any], sheet: Any) -> None:
    """The GIF of the sheet's thumbnails ``th``, quantized once to one palette taken from the
    sheet (no per-frame palette search). The median cut runs on every second row and column of
    the sheet: 3.4× faster than on all of it (58 against 200 ms, the cow's 36 thumbnails), and
    the frames' mean error 0.392 against 0.387 of 255 levels (largest frame mean 0.514 against
    0.505)."""
    from PIL import Image

    every_other = Image.fromarray(np.ascontiguousarray(np.asarray(sheet)[::2, ::2]))
    palette = every_other.quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    frames = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in th]
    with atomic_path(path) as tmp:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=80, loop=0)
