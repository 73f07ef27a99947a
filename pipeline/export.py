"""Dense voxel exports of a baked grid (``sdfbake export GRID --dense N``).

For models that train on voxels: the grid's field resampled at the centres of an ``N³``
lattice over a crop box, as a float32 ``.npy`` (world units, negative inside, indexed
``[x, y, z]``) with a JSON sidecar that says where the box lies. Inside the stored band a value
is the grid's trilinear interpolation (exact before quantization, docs/FORMAT.md); beyond it,
the far field's conservative bound, which keeps the sign and is at most the distance.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sdfbake.pipeline.grid import BRICK, Grid

log = logging.getLogger("sdfbake.export")

# largest N of a dense export: 1024³ float32 is 4 GiB
MAX_DENSE = 1024


@dataclass(frozen=True)
class CropBox:
    """An axis-aligned world box: ``lo`` and ``hi`` (3,) float64, world units, lo < hi."""

    lo: np.ndarray
    hi: np.ndarray


def surface_box(grid: Grid) -> CropBox:
    """The cube around the stored bricks (every point within the band of the surface), centred
    on their box, its side their largest extent, moved inside the grid's domain; the whole
    domain for a grid without bricks. A cube, so the exported voxels are cubes."""
    lo_d, hi_d = grid.bounds
    if grid.n_bricks == 0:
        return CropBox(np.asarray(lo_d, np.float64), np.asarray(hi_d, np.float64))
    coords = grid.brick_coords
    h = grid.voxel_size * BRICK
    lo = grid.origin + h * coords.min(axis=0)
    hi = grid.origin + h * (coords.max(axis=0) + 1)
    side = float((hi - lo).max())
    start = (lo + hi) / 2.0 - side / 2.0
    start = np.clip(start, lo_d, np.asarray(hi_d) - side)
    return CropBox(start, start + side)


def parse_crop(text: str, grid: Grid) -> CropBox:
    """``surface`` (:func:`surface_box`), ``domain`` (the grid's whole box) or six world
    coordinates ``x0,y0,z0,x1,y1,z1``; ``ValueError`` naming the problem otherwise."""
    if text == "surface":
        return surface_box(grid)
    if text == "domain":
        lo, hi = grid.bounds
        return CropBox(np.asarray(lo, np.float64), np.asarray(hi, np.float64))
    try:
        v = np.array([float(t) for t in text.split(",")])
    except ValueError:
        raise ValueError(f"--crop {text}: not surface, domain or six numbers "
                         "x0,y0,z0,x1,y1,z1") from None
    if v.shape != (6,) or not np.isfinite(v).all():
        raise ValueError(f"--crop {text}: needs six finite numbers x0,y0,z0,x1,y1,z1")
    if not (v[:3] < v[3:]).all():
        raise ValueError(f"--crop {text}: each low corner coordinate must be below the high one")
    return CropBox(v[:3], v[3:])


def dense_export(grid: Grid, n: int, box: CropBox) -> np.ndarray:
    """(n, n, n) float32 signed distances, world units, at the cell centres
    ``lo + (index + ½) · (hi − lo) / n`` of ``box``, indexed ``[x, y, z]``; NaN where a
    centre lies outside the grid's domain. Sampled a slab of constant x at a time."""
    if not 1 <= n <= MAX_DENSE:
        raise ValueError(f"--dense {n}: must be an integer from 1 to {MAX_DENSE}")
    axes = [box.lo[a] + (np.arange(n) + 0.5) * (box.hi[a] - box.lo[a]) / n for a in range(3)]
    yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), axis=-1).reshape(-1, 2)
    out = np.empty((n, n, n), np.float32)
    for i, x in enumerate(axes[0]):
        pts = np.column_stack([np.full(len(yz), x), yz])
        out[i] = grid.sample(pts).reshape(n, n)
    return out


def export_file(grid_path: str | Path, out: str | Path, n: int, crop: str = "surface"
                ) -> dict[str, Any]:
    """Write ``out`` (.npy) and ``out`` with suffix ``.json`` (the crop box and what the
    values are), both atomically; return the sidecar's content."""
    from sdfbake.pipeline.atomic import atomic_path, write_json
    from sdfbake.pipeline.grid import load_grid

    grid = load_grid(grid_path)
    box = parse_crop(crop, grid)
    dense = dense_export(grid, n, box)
    out = Path(out)
    with atomic_path(out, suffix=".npy") as tmp:
        np.save(tmp, dense)
    meta = {
        "grid": str(grid_path),
        "grid_data_sha256": grid.metadata.get("data_sha256"),
        "shape": [n, n, n],
        "dtype": "float32",
        "index_order": "[x, y, z]: value[i, j, k] at (x_i, y_j, z_k)",
        "positions": "cell centres: lo + (index + 0.5) * spacing",
        "lo": box.lo.tolist(),
        "hi": box.hi.tolist(),
        "spacing": ((box.hi - box.lo) / n).tolist(),
        "crop": crop,
        "units": "world (the source mesh's units)",
        "values": "signed distance, negative inside: trilinear in the stored band, a "
                  "conservative far-field bound beyond it, NaN outside the grid's domain",
        "outside_domain": int(np.isnan(dense).sum()),
    }
    write_json(out.with_suffix(".json"), meta)
    log.info("%s: %d³ → %s", grid_path, n, out)
    return meta
