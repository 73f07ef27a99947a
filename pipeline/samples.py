"""Stage ``samples``: (point, signed distance) training samples of one repaired mesh.

The samples DeepSDF-style and occupancy models train on (docs/DATASETS.md): points on the
surface moved by Gaussians of a few widths (``near``) and points uniform in a box
(``uniform``), each with its **exact** signed distance — libigl's point–triangle distance to
the repaired mesh, not the grid's trilinear value — and the bake's side: the generalized
winding number asked as the bake asks it (docs/BAKE.md "Signs"), so a sample's sign is the
grid's wherever the grid's is not within rounding of the surface.

Frames: the repaired mesh lives in the *canonical* frame (the unit cube, pipeline/repair.py);
``world_from_canonical`` maps it to the source's units; the samples are stored in the
*normalized* frame of ``samples.normalization``. Every map is a uniform scale and a
translation, so distances scale by the same factor as lengths.

:func:`make_samples` is the pure core (arrays in, a :class:`SampleSet` out);
:func:`samples_file` is the stage's file adapter.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sdfbake.pipeline.config import SamplesConfig
from sdfbake.pipeline.errors import BakeError

log = logging.getLogger("sdfbake.samples")

SAMPLES_FILE = "samples.npz"
REPORT_FILE = "samples.json"

# ``kind`` of a uniform sample (near samples hold the index of their sigma)
UNIFORM = -1

# the bake's winding-number queries (renderer/src/bake.cpp ``winding_inside``): β = 3, then
# β = 8 within 0.1 of ½, then every face summed exactly within 0.02 of ½
_BETA, _BETA_FINE, _MARGIN, _MARGIN_EXACT = 3.0, 8.0, 0.1, 0.02

# points per distance query: bounds the temporaries (~100 B a point) and paces the progress
CHUNK = 1 << 16


@dataclass(frozen=True)
class SampleSet:
    """The samples of one mesh, in the normalized frame.

    Attributes
    ----------
    points : (n, 3) float32
        Positions, normalized units, (x, y, z).
    distances : (n,) float32
        Exact signed distance at each point, normalized units, negative inside.
    gradients : (n, 3) float32 or None
        Unit gradient of the signed distance (from the nearest surface point; the face's
        normal on the surface).
    kind : (n,) int8
        ``i`` ≥ 0: a near sample of ``sigmas[i]``; ``UNIFORM`` (−1): a uniform one.
    sigmas : (k,) float64
        Offset standard deviation of each near kind, normalized units, per axis.
    normalized_from_world : (4, 4) float64
        Row-major affine map of world (source units) positions to normalized ones.
    uniform_box : (2, 3) float64
        Low and high corners of the uniform samples' box, normalized units.
    normalization : str
        ``unit_sphere``, ``unit_cube`` or ``world``.
    """

    points: np.ndarray
    distances: np.ndarray
    gradients: np.ndarray | None
    kind: np.ndarray
    sigmas: np.ndarray
    normalized_from_world: np.ndarray
    uniform_box: np.ndarray
    normalization: str

    @property
    def scale(self) -> float:
        """Normalized units per world unit."""
        return float(self.normalized_from_world[0, 0])


# ---- frames ----------------------------------------------------------------------------------

def normalized_from_canonical(V: np.ndarray, world_from_canonical: np.ndarray,
                              normalization: str) -> np.ndarray:
    """(4, 4) map of canonical positions to the normalized frame.

    ``unit_sphere``: the bounding box's centre at 0 and the farthest vertex from it at
    distance 1 (DeepSDF's frame); ``unit_cube``: the same centre, the longest side of the box
    1, so the mesh fills ``[-½, ½]³`` (Occupancy Networks'); ``world``: the source's own units
    (``world_from_canonical``).

    Parameters
    ----------
    V : (m, 3) float64
        The repaired mesh's vertices, canonical units.
    world_from_canonical : (4, 4) float64
        The repair stage's map (uniform scale and translation).
    normalization : str
        One of the three frames above.
    """
    if normalization == "world":
        return np.asarray(world_from_canonical, np.float64).copy()
    lo, hi = V.min(axis=0), V.max(axis=0)
    centre = (lo + hi) / 2.0
    if normalization == "unit_sphere":
        size = float(np.sqrt(((V - centre) ** 2).sum(axis=1).max()))
    elif normalization == "unit_cube":
        size = float((hi - lo).max())
    else:
        raise ValueError(f"normalization {normalization!r}: not unit_sphere, unit_cube or world")
    if not size > 0:
        raise ValueError("the mesh is a single point: no normalized frame")
    out = np.eye(4)
    out[:3, :3] /= size
    out[:3, 3] = -centre / size
    return out


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:3, :3].T + m[:3, 3]


def uniform_box(normalization: str, canonical_to_normalized: np.ndarray) -> np.ndarray:
    """(2, 3) box of the uniform samples, normalized units: ``[-1, 1]³`` for unit_sphere (the
    bounding sphere's cube), ``[-½, ½]³`` for unit_cube, and the grid's domain (the canonical
    unit cube) in world units for world."""
    if normalization == "unit_sphere":
        return np.array([[-1.0] * 3, [1.0] * 3])
    if normalization == "unit_cube":
        return np.array([[-0.5] * 3, [0.5] * 3])
    return _apply(canonical_to_normalized, np.array([[0.0] * 3, [1.0] * 3]))


# ---- draws -----------------------------------------------------------------------------------

def surface_points(V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform on the surface (area-weighted face, uniform barycentrics), (n, 3)."""
    tri = V[F]  # (f, 3, 3)
    cdf = np.cumsum(face_areas(V, F))
    if not cdf[-1] > 0:
        raise ValueError("the mesh has no area: no surface to draw points on")
    face = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(F) - 1)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    t = tri[face]
    return ((1.0 - s)[:, None] * t[:, 0] + (s * (1.0 - r2))[:, None] * t[:, 1]
            + (s * r2)[:, None] * t[:, 2])


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(f,) triangle areas, squared units of ``V``."""
    tri = V[F]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def split_counts(total: int, parts: int) -> list[int]:
    """``total`` split into ``parts`` counts that differ by at most one, larger first."""
    base, extra = divmod(total, parts)
    return [base + (i < extra) for i in range(parts)]


# ---- the exact signed distance ---------------------------------------------------------------

def bake_inside(V: np.ndarray, F: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(n,) bool: whether each point of ``P`` (n, 3) is inside by the bake's rule, ``w > ½``
    with the winding tree asked more exactly near ½ (``_core.winding_number``; it releases
    the GIL and runs on every core, each point on its own, so the answer has no thread
    dependence)."""
    from sdfbake.renderer import _core

    w = _core.winding_number(V, F, P, _BETA)
    near = np.flatnonzero(np.abs(w - 0.5) < _MARGIN)
    if len(near):
        w[near] = _core.winding_number(V, F, np.ascontiguousarray(P[near]), _BETA_FINE)
        closest = near[np.abs(w[near] - 0.5) < _MARGIN_EXACT]
        if len(closest):
            w[closest] = _core.winding_number(V, F, np.ascontiguousarray(P[closest]), math.inf)
    return w > 0.5


def signed_distance(V: np.ndarray, F: np.ndarray, P: np.ndarray, gradients: bool = False,
                    progress: Callable[[int, int, str], None] | None = None,
                    ) -> tuple[np.ndarray, np.ndarray | None]:
    """Exact signed distance of points to a mesh, the bake's side.

    Parameters
    ----------
    V : (m, 3) float64
        Vertices (any units; the result is in the same units).
    F : (f, 3) int64
        Faces.
    P : (n, 3) float64
        Query points.
    gradients : bool
        Also return the unit gradient: ``±(p − c) / |p − c|`` with ``c`` the nearest surface
        point (− inside), the nearest face's unit normal where ``p`` is on the surface.
    progress : callable, optional
        ``progress(done, total, phase)`` after each chunk of ``CHUNK`` distance queries.

    Notes
    -----
    libigl's queries (one thread, ~2 µs a point near the surface) hold the GIL; the winding
    numbers (every core, GIL released) cost ~10× more near the surface: a thread running one
    while the other runs measured no faster on two cores, so they run one after the other.

    Returns
    -------
    distance : (n,) float64
        Negative inside.
    gradient : (n, 3) float64 or None
    """
    import igl

    V = np.ascontiguousarray(V, np.float64)
    F = np.ascontiguousarray(F, np.int64)
    P = np.ascontiguousarray(P, np.float64)
    tree = igl.AABB()
    tree.init(V, F)
    n = len(P)
    unsigned = np.empty(n)
    face = np.empty(n, np.int64)
    closest = np.empty((n, 3)) if gradients else None
    for start in range(0, n, CHUNK):
        part = slice(start, min(n, start + CHUNK))
        sq, i, c = tree.squared_distance(V, F, P[part])
        unsigned[part] = np.sqrt(np.maximum(np.asarray(sq, np.float64), 0.0))
        face[part] = np.asarray(i, np.int64).reshape(-1)
        if closest is not None:
            closest[part] = c
        if progress:
            progress(part.stop, n, "distances")
    inside = bake_inside(V, F, P)
    sign = np.where(inside, -1.0, 1.0)
    if closest is None:
        return sign * unsigned, None
    tri = V[F[face]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    on_surface = unsigned <= 1e-12 * max(1.0, float(np.abs(V).max()))
    away = (P - closest) / np.maximum(unsigned, 1e-300)[:, None]
    return sign * unsigned, np.where(on_surface[:, None], normal, sign[:, None] * away)


# ---- the core --------------------------------------------------------------------------------

def make_samples(V: np.ndarray, F: np.ndarray, world_from_canonical: np.ndarray,
                 cfg: SamplesConfig, seed: Any = None, resolution: int | None = None,
                 progress: Callable[[int, int, str], None] | None = None,
                 path: str = "mesh") -> SampleSet:
    """Near-surface and uniform samples of a repaired mesh with exact signed distances.

    Parameters
    ----------
    V : (m, 3) float64
        Repaired vertices, canonical units (inside the unit cube).
    F : (f, 3) int64
        Faces.
    world_from_canonical : (4, 4) float64
        The repair stage's map to the source's units.
    cfg : SamplesConfig
        Counts, sigmas and their unit, normalization, gradients. ``cfg.seed`` seeds the draws
        unless ``seed`` (anything ``numpy.random.SeedSequence`` takes) is given.
    resolution : int, optional
        The bake's cells per axis of the canonical cube; needed when ``sigma_unit`` is voxels.
    progress : callable, optional
        Passed to :func:`signed_distance`.
    path : str
        The source file, named in errors.

    Returns
    -------
    SampleSet
        ``cfg.near`` near samples (split evenly over the sigmas, in sigma order) followed by
        ``cfg.uniform`` uniform ones. Points are rounded to float32 *before* their distances
        are computed, so each stored distance is that of the stored point.
    """
    V = np.ascontiguousarray(V, np.float64)
    F = np.ascontiguousarray(F, np.int64)
    if len(F) == 0 or not face_areas(V, F).sum() > 0:
        raise BakeError(path, "samples", "the repaired mesh has no area", "nothing to sample")
    if cfg.near + cfg.uniform == 0:
        raise BakeError(path, "samples", "samples.near and samples.uniform are both 0",
                        "ask for some samples")
    norm_from_can = normalized_from_canonical(V, world_from_canonical, cfg.normalization)
    can_from_norm = np.linalg.inv(norm_from_can)
    scale = float(norm_from_can[0, 0])  # normalized units per canonical unit

    # ---- sigmas in canonical units ----
    sig = np.asarray(cfg.sigmas, np.float64)
    if cfg.sigma_unit == "voxels":
        if not resolution:
            raise BakeError(path, "samples", "sigma_unit voxels needs the bake's resolution",
                            "bake.json has none: rerun the tile stage")
        sig_canonical = sig / resolution
    else:
        centre = (V.min(axis=0) + V.max(axis=0)) / 2.0
        sig_canonical = sig * float(np.sqrt(((V - centre) ** 2).sum(axis=1).max()))

    # ---- draws (one generator, in a fixed order: the same seed gives the same points) ----
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed if seed is None else seed))
    parts, kinds = [], []
    for i, (count, s) in enumerate(zip(split_counts(cfg.near, len(sig)), sig_canonical)):
        base = surface_points(V, F, count, rng)
        parts.append(base + rng.standard_normal((count, 3)) * s)
        kinds.append(np.full(count, i, np.int8))
    box = uniform_box(cfg.normalization, norm_from_can)
    unit = rng.random((cfg.uniform, 3))
    uniform_norm = box[0] + unit * (box[1] - box[0])
    near_norm = _apply(norm_from_can, np.concatenate(parts)) if parts else np.empty((0, 3))
    points = np.concatenate([near_norm, uniform_norm]).astype(np.float32)
    kind = np.concatenate([*kinds, np.full(cfg.uniform, UNIFORM, np.int8)])

    # ---- exact distances at the stored (float32) points ----
    canonical = _apply(can_from_norm, points.astype(np.float64))
    dist, grad = signed_distance(V, F, canonical, cfg.gradients, progress)
    world_from_can = np.asarray(world_from_canonical, np.float64)
    return SampleSet(
        points=points,
        distances=(dist * scale).astype(np.float32),
        gradients=None if grad is None else grad.astype(np.float32),
        kind=kind,
        sigmas=sig_canonical * scale,
        normalized_from_world=norm_from_can @ np.linalg.inv(world_from_can),
        uniform_box=box,
        normalization=cfg.normalization,
    )


# ---- the file adapter ------------------------------------------------------------------------

def save_samples(path: Path, s: SampleSet) -> None:
    """``samples.npz``, uncompressed (every array can be memory-mapped, ``sdfbake.data``),
    written atomically."""
    from sdfbake.pipeline.atomic import atomic_path

    arrays: dict[str, np.ndarray] = {
        "points": s.points, "distances": s.distances, "kind": s.kind, "sigmas": s.sigmas,
        "normalized_from_world": s.normalized_from_world,
        "world_from_normalized": np.linalg.inv(s.normalized_from_world),
        "uniform_box": s.uniform_box,
        "normalization": np.array(s.normalization),
    }
    if s.gradients is not None:
        arrays["gradients"] = s.gradients
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def sample_seed(seed: int, source_sha256: str | None) -> list[int]:
    """The entropy of a mesh's draws: the config's seed and the source file's SHA-256, so
    meshes of one batch get different points and a mesh gets the same ones wherever it lies."""
    return [int(seed), int(source_sha256[:16], 16) if source_sha256 else 0]


def samples_file(mesh_dir: Path, cfg: SamplesConfig,
                 progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    """The stage: read ``repaired.ply``, ``repair.json`` and ``bake.json`` of ``mesh_dir``;
    write ``samples.npz`` and ``samples.json`` (counts, sigmas, normalization, seconds, hash).
    The winding numbers run on every core the process may use (its affinity), the distance
    queries on one; the bytes are the same for any number of cores."""
    from sdfbake.pipeline.atomic import sha256_file, write_json
    from sdfbake.pipeline.meshio import load_mesh

    mesh_dir = Path(mesh_dir)
    repair = json.loads((mesh_dir / "repair.json").read_text())
    bake = json.loads((mesh_dir / "bake.json").read_text())
    V, F = load_mesh(mesh_dir / "repaired.ply")
    t0 = time.perf_counter()
    s = make_samples(V, F, np.asarray(repair["world_from_canonical"], np.float64), cfg,
                     seed=sample_seed(cfg.seed, repair.get("source_sha256")),
                     resolution=bake.get("resolution"), progress=progress,
                     path=bake.get("source", str(mesh_dir)))
    seconds = time.perf_counter() - t0
    save_samples(mesh_dir / SAMPLES_FILE, s)
    near = int((s.kind != UNIFORM).sum())
    report = {
        "near": near, "uniform": len(s.kind) - near, "sigmas": s.sigmas.tolist(),
        "normalization": s.normalization, "scale": s.scale,
        "normalized_from_world": s.normalized_from_world.tolist(),
        "gradients": s.gradients is not None, "seconds": seconds,
        "samples_per_second": len(s.kind) / seconds if seconds > 0 else None,
        "samples_sha256": sha256_file(mesh_dir / SAMPLES_FILE),
    }
    write_json(mesh_dir / REPORT_FILE, report)
    log.info("%d samples in %.2f s (%.0f a second)", len(s.kind), seconds, len(s.kind) / seconds)
    return report
