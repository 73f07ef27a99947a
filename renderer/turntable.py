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
from sdfbake.renderer.camera import Camera, framed_turntable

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
    and queries stay the pixel centre's). The image is bitwise independent of ``threads``.
    Loader grids keep the tracer's per-brick tables across renders (``_core.TraceCache``).

    Example
    -------
    >>> from sdfbake.renderer.camera import Camera  # doctest: +SKIP
    >>> r = render(load_grid("sdf.safetensors"), Camera((0, 0, 3), (0, 0, 0)))  # doctest: +SKIP
    >>> r.stats["pixel_queries_per_pixel"]  # doctest: +SKIP
    """
    out = _core.render(
        grid.tensors, int(grid.resolution), float(grid.voxel_size),
        tuple(float(v) for v in np.asarray(grid.origin, dtype=np.float64)),
        eye=tuple(map(float, camera.eye)), target=tuple(map(float, camera.target)),
        up=tuple(map(float, camera.up)), fov_deg=float(camera.fov_deg), width=int(camera.width),
        height=int(camera.height), orthographic=bool(camera.orthographic),
        ortho_height=float(camera.ortho_height), mode=mode, interpolation=interpolation,
        threads=int(threads), offset=float(offset), ao=bool(ao),
        ao_range_voxels=_band_voxels(grid), samples=int(samples), tile_size=int(tile_size),
        over_relaxation=float(over_relaxation), cache=_trace_cache(grid),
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
    return RenderResult(out["rgb"], out["depth"], out["normal"], out["mask"], out["queries"], stats)


def _band_voxels(grid: Any) -> float:
    """The half-width of the band where ``grid``'s values are distances, voxels."""
    band = float(getattr(grid, "metadata", {}).get("band_voxels", 0.0) or 0.0)
    return band if band > 0 else 3.0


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
    convex hull's vertices of the lattice samples within one voxel of it (|v| ≤ h, every
    stored brick). The stored bricks' box corners when there are too few such samples."""
    from scipy.spatial import ConvexHull, QhullError

    from sdfbake.pipeline.grid import _brick_coords

    h, origin = float(grid.voxel_size), np.asarray(grid.origin, np.float64)
    t = grid.tensors
    scale = np.asarray(t["brick_scale"], np.float64)
    offset = np.asarray(t["brick_offset"], np.float64)
    data = np.asarray(t["brick_data"]).reshape(len(scale), -1)  # (b, 729), x slowest
    # |offset + scale q| ≤ h  ⇔  q in [(−h − offset)/scale, (h − offset)/scale] (scale > 0)
    safe = np.where(scale > 0, scale, 1.0)
    q_lo, q_hi = (-h - offset) / safe, (h - offset) / safe
    bi, si = np.nonzero((data >= q_lo[:, None]) & (data <= q_hi[:, None]) & (scale > 0)[:, None])
    if len(bi) < 4:
        lo, hi = stored_bounds(grid)
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    local = np.stack(np.unravel_index(si, (9, 9, 9)), axis=1)
    coords = _brick_coords(t["node_coord"], t["node_child"], len(scale)).astype(np.float64)
    pts = origin + h * (8.0 * coords[bi] + local)
    try:
        return pts[ConvexHull(pts).vertices]
    except QhullError:  # flat (a single plane of samples): every point may be extreme
        return pts


def _png(path: Path, rgb: np.ndarray) -> None:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(_to_u8(rgb)).save(tmp, format="PNG")


def _to_u8(rgb: np.ndarray) -> np.ndarray:
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def _exr(path: Path, r: RenderResult) -> None:
    import OpenImageIO as oiio

    h, w = r.depth.shape
    channels = ("R", "G", "B", "Z", "N.x", "N.y", "N.z", "queries")
    pixels = np.concatenate(
        [r.rgb, r.depth[..., None], r.normal, r.queries[..., None].astype(np.float32)], axis=-1
    ).astype(np.float32)
    spec = oiio.ImageSpec(w, h, len(channels), oiio.FLOAT)
    spec.channelnames = channels
    spec.attribute("compression", "zip")
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise OSError(f"{path}: OpenImageIO cannot write EXR: {oiio.geterror()}")
        try:
            if not out.open(str(tmp), spec) or not out.write_image(np.ascontiguousarray(pixels)):
                raise OSError(f"{path}: OpenImageIO failed: {out.geterror()}")
        finally:
            out.close()


def _heatmap(path: Path, queries: np.ndarray, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5), dpi=100)
    im = ax.imshow(queries, cmap="inferno", vmin=0, vmax=max(8, float(np.percentile(queries, 99.5))))
    ax.set_title(title)
    ax.axis("off")
    fig.colorbar(im, ax=ax, label="pixel-level distance queries")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)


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
        Receives ``frame_%03d.png``, ``frame_%03d.exr`` (channels R, G, B, Z, N.x, N.y, N.z,
        queries; float32), ``contact_sheet.png``, ``turntable.gif``, ``queries_heatmap.png``
        (frame 0) and ``render.json`` (cameras, per-frame stats, means, histogram, timings).
    cfg : sdfbake.pipeline.config.RenderConfig
        frames, size, elevation, fov, mode, ambient_occlusion, samples. Each frame is framed on
        its own (:func:`framed_turntable` on :func:`surface_hull`): the surface spans
        ``FRAME_FILL`` of the frame's width or height, whichever binds.
    mode : "frustum" | "pixel" | None
        Overrides ``cfg.mode``.
    threads : int
        0 = all cores.
    progress : callable(done, total), optional
        Called after each frame.

    Returns
    -------
    dict : the content of ``render.json``.
    """
    from sdfbake import load_grid

    t_start = time.perf_counter()
    grid = load_grid(grid_or_path) if isinstance(grid_or_path, (str, Path)) else grid_or_path
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mode = mode or cfg.mode
    hull = surface_hull(grid)
    lo, hi = hull.min(axis=0), hull.max(axis=0)
    center = 0.5 * (lo + hi)
    radius = float(np.sqrt(((hull - center) ** 2).sum(axis=1).max()))
    cams = framed_turntable(hull, int(cfg.frames), cfg.elevation, cfg.fov, int(cfg.size), FRAME_FILL)
    frames, thumbs = [], []
    heat = None
    for i, cam in enumerate(cams):
        r = render(grid, cam, mode=mode, threads=threads, ao=bool(cfg.ambient_occlusion), samples=int(cfg.samples))
        _png(out_dir / f"frame_{i:03d}.png", r.rgb)
        _exr(out_dir / f"frame_{i:03d}.exr", r)
        thumbs.append(_to_u8(r.rgb))
        if heat is None:
            heat = r.queries
        stats = {k: v for k, v in r.stats.items() if k != "histogram"}
        stats["histogram"] = r.stats["histogram"]
        frames.append({"frame": i, "camera": {"eye": list(cam.eye), "target": list(cam.target),
                                                "up": list(cam.up), "fov_deg": cam.fov_deg,
                                                "width": cam.width, "height": cam.height},
                       "stats": stats})
        log.info("render: frame %d/%d: %.1f ms, %.2f pixel + %.2f frustum queries/pixel",
                 i + 1, len(cams), 1e3 * r.stats["wall_s"], r.stats["pixel_queries_per_pixel"],
                 r.stats["frustum_queries_per_pixel"])
        if progress is not None:
            progress(i + 1, len(cams))
    _write_sheet_and_gif(out_dir, thumbs)
    if heat is not None:
        _heatmap(out_dir / "queries_heatmap.png", heat, f"pixel-level queries, frame 0 ({mode})")
    hist = np.sum([f["stats"]["histogram"] for f in frames], axis=0) if frames else np.zeros(0)
    def mean(key: str) -> float:
        return float(np.mean([f["stats"][key] for f in frames])) if frames else 0.0

    report = {
        "mode": mode,
        "frames": len(frames),
        "size": int(cfg.size),
        "samples": int(cfg.samples),
        "ambient_occlusion": bool(cfg.ambient_occlusion),
        "frame_fill": FRAME_FILL,
        "threads": threads,
        "grid": {"resolution": int(grid.resolution), "voxel_size": float(grid.voxel_size),
                 "origin": np.asarray(grid.origin, np.float64).tolist()},
        "bounds": {"lo": lo.tolist(), "hi": hi.tolist(), "center": center.tolist(), "radius": radius},
        "means": {k: mean(k) for k in ("frustum_queries_per_pixel", "pixel_queries_per_pixel",
                                       "total_queries_per_pixel", "wall_s", "mrays_per_s")},
        "histogram": hist.tolist(),
        "render_seconds": float(sum(f["stats"]["wall_s"] for f in frames)),
        "total_seconds": time.perf_counter() - t_start,
        "per_frame": frames,
    }
    write_json(out_dir / "render.json", report)
    return report


def _write_sheet_and_gif(out_dir: Path, thumbs: list[np.ndarray]) -> None:
    from PIL import Image

    if not thumbs:
        return
    cols = math.ceil(math.sqrt(len(thumbs)))
    rows = math.ceil(len(thumbs) / cols)
    th = [Image.fromarray(t).resize((max(1, t.shape[1] // 2), max(1, t.shape[0] // 2))) for t in thumbs]
    w, h = th[0].size
    sheet = Image.new("RGB", (cols * w, rows * h))
    for i, im in enumerate(th):
        sheet.paste(im, ((i % cols) * w, (i // cols) * h))
    with atomic_path(out_dir / "contact_sheet.png") as tmp:
        sheet.save(tmp, format="PNG")
    frames = [Image.fromarray(t) for t in thumbs]
    with atomic_path(out_dir / "turntable.gif") as tmp:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=80, loop=0)
