"""OpenVDB adapter: our grid ↔ a ``.vdb`` level set, and OpenVDB's own mesh → level set.

Geometry (both directions): VDB voxel ``(i, j, k)`` of a written file *is* our sample
``(i, j, k)``, at world ``origin + voxel_size * (i, j, k)``; distances are world units,
negative inside. The work is in C++ (``renderer/src/vdb_io.cpp``); this module only moves
arguments, files and errors.

Errors: a missing file raises :class:`FileNotFoundError`; every other file problem (no float
grid, a fog volume, a rotated or non-uniform transform, a corrupt file) raises
:class:`VdbError` (a ``RuntimeError``) whose message starts with the file's path.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sdfbake.pipeline.atomic import atomic_path
from sdfbake.renderer import _core

VdbError = _core.VdbError

log = logging.getLogger(__name__)

__all__ = [
    "VdbError",
    "inspect_vdb",
    "mesh_to_level_set",
    "probe_vdb",
    "read_level_set",
    "write_level_set_arrays",
    "write_vdb",
]


class GridLike(Protocol):
    """What :func:`write_vdb` needs of ``sdfbake.pipeline.grid.Grid``."""

    tensors: dict[str, np.ndarray]
    metadata: dict[str, str]


def _meta_value(metadata: dict[str, Any], key: str) -> Any:
    # The file stores every metadata value as a string (numbers and arrays as JSON).
    value = metadata[key]
    return json.loads(value) if isinstance(value, str) else value


def _meta_string(value: Any) -> str:
    # The loader parses values (numbers, (4, 4) ndarrays); VDB metadata keeps the file's strings.
    if isinstance(value, str):
        return value
    if isinstance(value, (np.ndarray, np.generic)):
        value = value.tolist()
    return json.dumps(value)


def write_level_set_arrays(
    path: str | os.PathLike,
    tensors: dict[str, np.ndarray],
    metadata: dict[str, Any],
    band_voxels: float | None = None,
) -> dict[str, Any]:
    """Write FORMAT.md tensors + metadata to ``path`` as an OpenVDB level set, atomically.

    ``metadata`` must hold ``resolution``, ``voxel_size`` (world units) and ``origin``
    (world position of sample (0, 0, 0)); every entry is also attached to the VDB grid as a
    string. The level set's background (narrow-band half-width) is ``band_voxels`` voxels,
    default ``metadata["band_voxels"]``. Returns ``{active_voxels, leaf_count,
    build_seconds, write_seconds}``.
    """
    path = Path(path)
    if band_voxels is None:
        band_voxels = float(_meta_value(metadata, "band_voxels"))
    resolution = int(_meta_value(metadata, "resolution"))
    voxel_size = float(_meta_value(metadata, "voxel_size"))
    origin = tuple(float(x) for x in _meta_value(metadata, "origin"))
    strings = {str(k): _meta_string(v) for k, v in metadata.items()}
    with atomic_path(path) as tmp:
        stats = _core.write_level_set(
            str(tmp), tensors, resolution, voxel_size, origin, float(band_voxels), strings
        )
    log.info("wrote %s: %d active voxels, %d leaves", path, stats["active_voxels"],
             stats["leaf_count"])
    return stats


def write_vdb(
    path: str | os.PathLike, grid: GridLike, band_voxels: float | None = None
) -> dict[str, Any]:
    """Write a loaded grid (``sdfbake.pipeline.grid.Grid``) to ``path`` as a ``.vdb`` level set.

    Atomic (a temporary name in the same folder, then ``os.replace``). See
    :func:`write_level_set_arrays` for ``band_voxels`` and the returned statistics.

    Example::

        grid = load_grid("results/bunny/sdf.safetensors")
        write_vdb("results/bunny/sdf.vdb", grid)
    """
    return write_level_set_arrays(path, grid.tensors, grid.metadata, band_voxels)


def _existing(path: str | os.PathLike) -> str:
    if not os.path.isfile(path):
        raise FileNotFoundError(2, f"{path}: no such VDB file", str(path))
    return str(path)


def read_level_set(path: str | os.PathLike, grid_name: str = "") -> dict[str, Any]:
    """Read a ``.vdb`` level set into our layout (float samples, not yet quantized).

    Returns a dict: ``tile_child`` (T, T, T) int32, ``tile_value`` (T, T, T) float32,
    ``node_coord`` (n, 3) int32, ``node_child`` (n, 8, 8, 8) int32, ``node_value``
    (n, 8, 8, 8) float32 (+inf past the grid edge), ``brick_values`` (b, 9, 9, 9) float32
    world units; ``resolution`` N, ``voxel_size``, ``origin`` (world, sample (0, 0, 0)),
    ``index_offset`` (the VDB voxel of sample (0, 0, 0)), ``background`` (the band
    half-width, world units), ``far_bound`` (|far value| = background - sqrt(3)/2 voxel: a
    lower bound on |d| away from the band of a proper level set), ``active_voxels``,
    ``grid_name`` and the grid's ``metadata`` (strings).
    """
    return _core.read_level_set(_existing(path), grid_name)


def inspect_vdb(path: str | os.PathLike, grid_name: str = "") -> dict[str, Any]:
    """What OpenVDB says about a float grid in ``path`` (class, transform, counts, metadata)."""
    return _core.inspect_level_set(_existing(path), grid_name)


def probe_vdb(
    path: str | os.PathLike, ijk: np.ndarray, grid_name: str = ""
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenVDB's accessor at index coordinates ``ijk`` (n, 3): (values, active, world (n, 3))."""
    ijk = np.ascontiguousarray(ijk, dtype=np.int32).reshape(-1, 3)
    values, active, world = _core.probe_level_set(_existing(path), ijk, grid_name)
    return values, active.astype(bool), world


def mesh_to_level_set(
    vertices: np.ndarray,
    faces: np.ndarray,
    voxel_size: float,
    half_width: float = 3.0,
    path: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """OpenVDB's ``tools::meshToLevelSet`` (the speed peer of our bake).

    ``vertices`` (n, 3) float32/float64 world units, ``faces`` (m, 3) int32/int64,
    ``voxel_size`` world units, band ±``half_width`` voxels. Returns ``{active_voxels,
    leaf_count, seconds, write_seconds}``; ``seconds`` times meshToLevelSet alone. With
    ``path`` the level set is also written there (atomically).
    """
    vertices = np.ascontiguousarray(vertices)
    faces = np.ascontiguousarray(faces)
    if path is None:
        return _core.mesh_to_level_set(vertices, faces, float(voxel_size), float(half_width), "")
    with atomic_path(path) as tmp:
        return _core.mesh_to_level_set(
            vertices, faces, float(voxel_size), float(half_width), str(tmp)
        )
