"""The canonical frame and the world: every bake works in canonical units (the mesh's bounding
box centred in [padding, 1 − padding]³, uniform scale), and ``world_from_canonical`` (4 × 4,
column-vector convention, recorded in repair.json and the grid's metadata) maps back.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np


def canonical_transform(V: np.ndarray, padding: float) -> tuple[float, np.ndarray]:
    """Uniform scale s and translation t (3,) mapping V's bbox, centred, into
    [padding, 1 − padding]³: canonical = V * s + t. Raises ValueError for a single point."""
    lo, hi = V.min(axis=0), V.max(axis=0)
    extent = float((hi - lo).max())
    if not extent > 0 or not 0 <= padding < 0.5:
        raise ValueError(f"cannot fit extent {extent} with padding {padding} into the unit cube")
    scale = (1.0 - 2.0 * padding) / extent
    translation = 0.5 - scale * (lo + hi) / 2.0
    return scale, translation


def world_from_canonical(scale: float, translation: np.ndarray) -> np.ndarray:
    """The 4 × 4 matrix taking canonical points (homogeneous column vectors) back to world."""
    M = np.eye(4)
    M[:3, :3] /= scale
    M[:3, 3] = -np.asarray(translation) / scale
    return M


def to_world(V: np.ndarray, world_from_canonical: np.ndarray) -> np.ndarray:
    """Canonical points (n, 3) → world, by the 4 × 4 matrix (column-vector convention)."""
    M = np.asarray(world_from_canonical, dtype=np.float64).reshape(4, 4)
    return V @ M[:3, :3].T + M[:3, 3]


def read_world_from_canonical(value: Any) -> np.ndarray:
    """The 4 × 4 matrix from a record: a nested list, or its JSON text (grid metadata)."""
    return np.asarray(json.loads(value) if isinstance(value, str) else value, dtype=np.float64).reshape(4, 4)
