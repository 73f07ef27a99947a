"""Stage 2: exact signed distance on a sparse, hierarchical grid (canonical frame).

Input is a repaired, watertight mesh already fitted into the canonical unit cube. The output
:class:`SparseSdf` follows docs/FORMAT.md, still in **canonical units** and float32 (the tile
stage converts to world units, float16 node values and quantized bricks):

- ``N`` cells per axis, ``h = 1/N``; sample ``(i, j, k)`` (x, y, z order, ``0 ≤ i ≤ N``) sits at
  ``h * (i, j, k)``; arrays are indexed ``[x][y][z]``.
- bricks of 8³ cells store 9³ samples (brick ``b`` holds samples ``8b … 8b+8``); tiles of 8³
  bricks; ``T = ceil(N / 64)`` tiles per axis.
- far tiles / far bricks carry a conservative signed value ``v``: ``|v| ≤ |d|`` over the whole
  region, sign of the region, ``|v| > band``.

:func:`compute_sdf` bakes a mesh with one of two engines (``sdf.engine``):

- ``native`` (default): the compiled narrow-band kernel (``_core.bake_sdf``, docs/BAKE.md):
  exact point–triangle distances over per-brick face lists, 8 lanes at a time, clamped at
  ``band + √3`` voxels (a lower bound beyond); signs from the generalized winding number;
  threads, no GIL. Stored bricks: those that may hold a point within the band.
- ``libigl``: the generic builder (:func:`build_sparse`) over the mesh oracle (libigl's exact
  point–triangle distance, sign from the fast winding number) in worker processes. It is the
  slow, independent reference; the builder also bakes analytic oracles in tests.

With ``shell_thickness_voxels = t > 0`` (``sdf.open_surfaces: shell`` on a mesh that repair
kept open) the field is ``|unsigned distance| − t/2``: the surface, sheet or not, becomes a
solid ``t`` voxels thick. A shell needs no sign: the native engine bakes the mesh together with
its reverse (every face twice, once each way; :func:`unsigned_mesh`), with the band widened by
``t/2``, and takes ``|v| − t/2`` of every value it returns (:func:`shell_of`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.numerics import round_toward_zero

log = logging.getLogger("sdfbake.sdf")

Progress = Callable[[int, int, str], None]

SQRT3 = math.sqrt(3.0)
BRICK = 8  # cells per brick edge
TILE = 8  # bricks per tile edge
# Below this many points a query runs in-process: a pool start (spawn) costs more than it saves.
MIN_PARALLEL_POINTS = 20_000
# Points per task sent to a worker. Measured on the bunny at 512³ (2 workers): 16k–128k are
# within a few percent of each other; 64k keeps the pickling overhead < 1 % and still balances.
CHUNK_POINTS = 65_536


@runtime_checkable
class SplitOracle(Protocol):
    """An oracle that can give the unsigned distance and the side separately.

    :func:`build_sparse` uses it to skip most sign queries inside active bricks (see
    :func:`_propagate_signs`). ``__call__`` must equal ``where(inside, -1, 1) * unsigned``.
    """

    def __call__(self, points: np.ndarray) -> np.ndarray: ...

    def unsigned_distance(self, points: np.ndarray) -> np.ndarray: ...

    def inside(self, points: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class SparseSdf:
    """Sparse exact SDF in the canonical frame (units: canonical, the unit cube).

    Shapes: ``T = ceil(N/64)``; ``tile_child`` int32 (T,T,T) −1 = far tile else node index;
    ``tile_value`` float32 (T,T,T) far value (0 for node tiles); ``node_coord`` int32 (n,3) tile
    coords; ``node_child`` int32 (n,8,8,8) −1 = far brick else brick index; ``node_value`` float32
    (n,8,8,8) far brick value (+inf outside ``[0, B)``, 0 for stored bricks); ``brick_coord``
    int32 (nb,3) brick coords; ``brick_values`` float32 (nb,9,9,9) exact signed distances.
    Far values are rounded toward zero to float32, so they stay conservative.
    """

    resolution: int
    voxel_size: float
    band_voxels: float
    tile_child: np.ndarray
    tile_value: np.ndarray
    node_coord: np.ndarray
    node_child: np.ndarray
    node_value: np.ndarray
    brick_coord: np.ndarray
    brick_values: np.ndarray
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def n_bricks(self) -> int:
        return int(self.brick_coord.shape[0])

    def locate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point (canonical units, (n,3)): ``(kind, value)``.

        ``kind``: 0 stored brick (value = trilinear), 1 far brick, 2 far tile (value = the far
        value). Points are clamped into the cube. The slow, obvious reference evaluator.
        """
        p = np.clip(np.asarray(points, dtype=np.float64).reshape(-1, 3), 0.0, 1.0)
        n_cells = self.resolution
        b_per_axis = n_cells // BRICK
        u = p * n_cells  # voxel units
        b = np.minimum(np.floor(u / BRICK).astype(np.int64), b_per_axis - 1)  # brick coords
        t = b // TILE
        kind = np.full(len(p), 2, dtype=np.int8)
        value = np.zeros(len(p), dtype=np.float64)
        tc = self.tile_child[t[:, 0], t[:, 1], t[:, 2]]
        far_tile = tc < 0
        value[far_tile] = self.tile_value[t[far_tile, 0], t[far_tile, 1], t[far_tile, 2]]
        nodes = ~far_tile
        lb = b - t * TILE
        bc = np.full(len(p), -1, dtype=np.int64)
        bc[nodes] = self.node_child[tc[nodes], lb[nodes, 0], lb[nodes, 1], lb[nodes, 2]]
        far_brick = nodes & (bc < 0)
        kind[far_brick] = 1
        value[far_brick] = self.node_value[tc[far_brick], lb[far_brick, 0], lb[far_brick, 1],
                                           lb[far_brick, 2]]
        stored = bc >= 0
        kind[stored] = 0
        if stored.any():
            bi = bc[stored]
            local = u[stored] - b[stored] * BRICK  # in [0, 8]
            i0 = np.minimum(np.floor(local).astype(np.int64), BRICK - 1)
            f = local - i0
            vals = self.brick_values
            acc = np.zeros(len(bi))
            for dx in (0, 1):
                wx = f[:, 0] if dx else 1.0 - f[:, 0]
                for dy in (0, 1):
                    wy = f[:, 1] if dy else 1.0 - f[:, 1]
                    for dz in (0, 1):
                        wz = f[:, 2] if dz else 1.0 - f[:, 2]
                        acc += wx * wy * wz * vals[bi, i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz]
            value[stored] = acc
        return kind, value

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (canonical units) at ``points`` (n,3): trilinear in stored bricks,
        the conservative far value elsewhere."""
        return self.locate(points)[1]

    def to_dense(self) -> np.ndarray:
        """All ``(N+1)³`` samples, float64 ``[x][y][z]``; far regions hold their far value.

        Stored bricks win on shared faces. Meant for small ``N`` (tests, debugging).
        """
        n1 = self.resolution + 1
        b_per_axis = self.resolution // BRICK
        dense = np.empty((n1, n1, n1), dtype=np.float64)
        for bx in range(b_per_axis):
            for by in range(b_per_axis):
                for bz in range(b_per_axis):
                    t = (bx // TILE, by // TILE, bz // TILE)
                    tc = self.tile_child[t]
                    if tc < 0:
                        v = self.tile_value[t]
                    else:
                        v = self.node_value[tc, bx % TILE, by % TILE, bz % TILE]
                    dense[8 * bx:8 * bx + 9, 8 * by:8 * by + 9, 8 * bz:8 * bz + 9] = v
        for (bx, by, bz), vals in zip(self.brick_coord, self.brick_values, strict=True):
            dense[8 * bx:8 * bx + 9, 8 * by:8 * by + 9, 8 * bz:8 * bz + 9] = vals
        return dense


# ---- the generic sparse builder --------------------------------------------------------------

def _sample_keys(brick_coord: np.ndarray, n_cells: int) -> np.ndarray:
    """Linear sample index ``(i*(N+1) + j)*(N+1) + k`` of every sample of every brick, (nb, 729)."""
    n1 = n_cells + 1
    r = np.arange(BRICK + 1, dtype=np.int64)
    local = (r[:, None, None] * n1 + r[None, :, None]) * n1 + r[None, None, :]
    base = ((brick_coord[:, 0].astype(np.int64) * BRICK * n1 + brick_coord[:, 1] * BRICK) * n1
            + brick_coord[:, 2] * BRICK)
    return base[:, None] + local.reshape(1, -1)


def _keys_to_points(keys: np.ndarray, n_cells: int) -> np.ndarray:
    """Canonical positions (n,3) float64 of linear sample indices."""
    n1 = n_cells + 1
    ijk = np.stack([keys // (n1 * n1), (keys // n1) % n1, keys % n1], axis=1)
    return ijk / float(n_cells)


def _propagate_signs(inverse: np.ndarray, first: np.ndarray, points: np.ndarray,
                     unsigned: np.ndarray, voxel_size: float,
                     inside: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, int]:
    """Side (True = inside) of every unique brick sample, querying ``inside`` for only a few.

    Samples are visited coarse to fine (lattices of stride 8, 4, 2, 1 inside each brick). A
    sample q takes the side of a coarser neighbour p (a corner of its stride-2s cell) when
    ``|d(p)| > |p − q|`` — q then lies in p's surface-free ball, so it is on p's side — and
    ``|d(p)| ≥ |d(q)|``, so the side always comes from a winding-number query at least as far
    from the surface as q (where it is most reliable); of those, the farthest p. Otherwise q is
    queried itself. Each hop stays in an empty ball, so the result can differ from per-point
    queries only where the winding number crosses 0.5 off the surface: within a few voxels of
    a hole wider than about two voxels.

    Works on the (nb, 9, 9, 9) brick layout with strided slices. A sample shared by bricks has
    the same candidate parents in each (they lie on the shared face or edge), so every copy
    reaches the same decision and unresolved samples are queried once each.

    ``inverse`` (nb, 729): unique index of each brick sample; ``first``: flat position in
    ``inverse`` of each unique sample's first copy. Returns (inside (n_unique,) bool, queries).
    """
    nb = inverse.shape[0]
    inv = inverse.reshape(nb, 9, 9, 9)
    dist = unsigned[inv]  # (nb, 9, 9, 9)
    side = np.zeros((nb, 9, 9, 9), dtype=bool)
    scratch = np.zeros(len(unsigned), dtype=bool)
    queried = 0

    def query(uids: np.ndarray) -> np.ndarray:
        nonlocal queried
        u = np.unique(uids)
        scratch[u] = inside(points[u])
        queried += len(u)
        return scratch[uids]

    corners = (slice(None), slice(None, None, 8), slice(None, None, 8), slice(None, None, 8))
    side[corners] = query(inv[corners].reshape(-1)).reshape(nb, 2, 2, 2)
    for s in (4, 2, 1):
        view = (slice(None),) + (slice(None, None, s),) * 3
        d_s, side_s, inv_s = dist[view], side[view], inv[view]
        for pat in range(1, 8):
            odd = [(pat >> (2 - axis)) & 1 for axis in range(3)]
            target = (slice(None),) + tuple(slice(1, None, 2) if o else slice(0, None, 2) for o in odd)
            hop = voxel_size * s * math.sqrt(sum(odd)) * (1.0 + 1e-9)
            dq = d_s[target]
            best_d = np.full(dq.shape, -1.0)
            best_side = np.zeros(dq.shape, dtype=bool)
            for corner in range(8):
                if any((corner >> (2 - axis)) & 1 and not odd[axis] for axis in range(3)):
                    continue  # even axes have one parent position only
                parent = (slice(None),) + tuple(
                    (slice(2, None, 2) if (corner >> (2 - axis)) & 1 else slice(0, -1, 2))
                    if odd[axis] else slice(0, None, 2) for axis in range(3))
                dp = d_s[parent]
                ok = (dp > hop) & (dp >= dq) & (dp > best_d)
                best_d[ok] = dp[ok]
                best_side[ok] = side_s[parent][ok]
            rest = best_d < 0.0
            if rest.any():
                best_side[rest] = query(inv_s[target][rest])
            side_s[target] = best_side
    return side.reshape(-1)[first], queried


def build_sparse(oracle: Callable[[np.ndarray], np.ndarray], resolution: int,
                 band_voxels: float = 3.0, far_min_step_voxels: float = 8.0,
                 progress: Progress | None = None) -> SparseSdf:
    """Bake a distance oracle into a :class:`SparseSdf` (canonical frame, the unit cube).

    ``oracle(points (n,3) float64) -> (n,) float64`` signed distance, negative inside, exact
    near the surface and 1-Lipschitz everywhere. If it is a :class:`SplitOracle`, the side of
    the brick samples is mostly propagated instead of queried (:func:`_propagate_signs`).

    Hierarchy: tile centres → brick centres of the tiles that may hold surface → all 9³
    samples of the active bricks (shared apron samples queried once).

    Example
    -------
    >>> sphere = lambda p: np.linalg.norm(p - 0.5, axis=1) - 0.3
    >>> sdf = build_sparse(sphere, 64)
    >>> bool(abs(sdf.sample(np.array([[0.8, 0.5, 0.5]]))[0]) < 1e-3)
    True
    """
    n_cells = int(resolution)
    if n_cells <= 0 or n_cells % BRICK:
        raise ValueError(f"resolution must be a positive multiple of {BRICK}, got {resolution}")
    if band_voxels <= 0:
        raise ValueError(f"band_voxels must be > 0, got {band_voxels}")
    h = 1.0 / n_cells
    b_per_axis = n_cells // BRICK
    t_per_axis = -(-b_per_axis // TILE)
    band = band_voxels * h
    brick_radius = 0.5 * BRICK * SQRT3 * h  # centre → corner of a brick
    tile_radius = 0.5 * BRICK * TILE * SQRT3 * h
    far_step = max(band, far_min_step_voxels * h)
    report: dict[str, Any] = {"resolution": n_cells, "band_voxels": float(band_voxels)}
    queries = 0
    split = isinstance(oracle, SplitOracle)

    def note(phase: str, t0: float, n: int) -> None:
        report[f"seconds_{phase}"] = round(time.perf_counter() - t0, 4)
        log.info("sdf %s: %d queries in %.2f s", phase, n, time.perf_counter() - t0)
        if progress is not None:
            progress(n, n, phase)

    # (a) tile centres
    t0 = time.perf_counter()
    tg = np.stack(np.meshgrid(*[np.arange(t_per_axis)] * 3, indexing="ij"), -1).reshape(-1, 3)
    tile_centre = (tg * (BRICK * TILE) + BRICK * TILE / 2) * h
    d_tile = np.asarray(oracle(tile_centre), dtype=np.float64)
    queries += len(tg)
    tile_bound = np.abs(d_tile) - tile_radius
    # > band also rules out an active brick (its centre is ≥ |d_t| − 28√3h away from the surface)
    far_tile = (tile_bound >= far_step) & (tile_bound > band)
    tile_child = np.full(len(tg), -1, dtype=np.int32)
    tile_value = np.where(far_tile, np.sign(d_tile) * tile_bound, 0.0)
    note("tiles", t0, len(tg))

    # (b) brick centres of the remaining tiles
    t0 = time.perf_counter()
    cand = np.flatnonzero(~far_tile)  # (x,y,z) order of tile coords
    lg = np.stack(np.meshgrid(*[np.arange(TILE)] * 3, indexing="ij"), -1).reshape(-1, 3)
    bcoord = (tg[cand][:, None, :] * TILE + lg[None, :, :])  # (nc, 512, 3)
    in_grid = np.all(bcoord < b_per_axis, axis=2)
    d_brick = np.full(in_grid.shape, np.inf)
    centres = (bcoord[in_grid] * BRICK + BRICK / 2) * h
    d_brick[in_grid] = oracle(centres)
    queries += len(centres)
    brick_bound = np.abs(d_brick) - brick_radius
    active = in_grid & (brick_bound <= band)
    node_val = np.where(in_grid, np.sign(d_brick) * brick_bound, np.inf)
    node_val[active] = 0.0
    # a tile without active bricks still collapses when the min over its bricks is a far step
    no_active = ~active.any(axis=1)
    tile_min = np.where(in_grid, brick_bound, np.inf).min(axis=1)
    sgn = np.where(in_grid, np.sign(d_brick), 0.0)
    one_side = np.all((sgn >= 0) | ~in_grid, axis=1) | np.all((sgn <= 0) | ~in_grid, axis=1)
    collapse = no_active & one_side & (tile_min >= far_step)
    inside_tile = np.all((sgn < 0) | ~in_grid, axis=1)
    tile_value[cand[collapse]] = np.where(inside_tile[collapse], -1.0, 1.0) * tile_min[collapse]
    keep = ~collapse
    node_tiles = cand[keep]
    tile_child[node_tiles] = np.arange(len(node_tiles), dtype=np.int32)
    node_coord = tg[node_tiles].astype(np.int32)
    active = active[keep]
    node_val = node_val[keep]
    bcoord = bcoord[keep]
    # bricks in node order, then x, y, z inside the node (the flat 512 axis is x-major)
    node_child = np.full(active.shape, -1, dtype=np.int32)
    node_child[active] = np.arange(int(active.sum()), dtype=np.int32)
    brick_coord = bcoord[active].astype(np.int32)
    report.update(tiles_far=int(far_tile.sum() + collapse.sum()), tiles_node=int(len(node_tiles)),
                  tiles_collapsed=int(collapse.sum()), bricks_far=int((in_grid[keep] & ~active).sum()),
                  bricks_active=int(len(brick_coord)))
    note("bricks", t0, len(centres))

    # (c) every sample of every active brick, each shared sample once
    t0 = time.perf_counter()
    keys = _sample_keys(brick_coord, n_cells)
    ukeys, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    del keys
    pts = _keys_to_points(ukeys, n_cells)
    if split:
        unsigned = np.asarray(oracle.unsigned_distance(pts), dtype=np.float64)
        note("samples", t0, len(pts))
        t0 = time.perf_counter()
        side, sign_queries = _propagate_signs(inverse.reshape(-1, 729), first, pts, unsigned, h,
                                              oracle.inside)
        signed = np.where(side, -unsigned, unsigned)
        report["sign_queries"] = int(sign_queries + queries)
        note("signs", t0, sign_queries)
    else:
        signed = np.asarray(oracle(pts), dtype=np.float64)
        note("samples", t0, len(pts))
    queries += len(pts)
    brick_values = signed[inverse.reshape(-1)].astype(np.float32).reshape(-1, 9, 9, 9)
    report.update(samples_unique=int(len(pts)), queries=int(queries))

    return SparseSdf(
        resolution=n_cells,
        voxel_size=h,
        band_voxels=float(band_voxels),
        tile_child=tile_child.reshape(t_per_axis, t_per_axis, t_per_axis),
        tile_value=round_toward_zero(tile_value, np.float32).reshape(t_per_axis, t_per_axis, t_per_axis),
        node_coord=node_coord.reshape(-1, 3),
        node_child=node_child.reshape(-1, TILE, TILE, TILE),
        node_value=round_toward_zero(node_val, np.float32).reshape(-1, TILE, TILE, TILE),
        brick_coord=brick_coord.reshape(-1, 3),
        brick_values=brick_values,
        report=report,
    )


# ---- the mesh oracle ---------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


class _MeshQueries:
    """libigl's AABB (exact point–triangle distance) and fast-winding-number tree for one mesh."""

    def __init__(self, V: np.ndarray, F: np.ndarray):
        import igl

        self.V = V
        self.F = F
        self.tree = igl.AABB()
        self.tree.init(V, F)
        self.fwn = igl.FastWindingNumberBVH()
        self.fwn.init(V, F, 2)

    def unsigned_distance(self, points: np.ndarray) -> np.ndarray:
        sqr_d, _, _ = self.tree.squared_distance(self.V, self.F, np.ascontiguousarray(points))
        return np.sqrt(sqr_d)

    def inside(self, points: np.ndarray) -> np.ndarray:
        return self.fwn.winding_number(np.ascontiguousarray(points), 2.0) > 0.5


def _worker_init(V: np.ndarray, F: np.ndarray) -> None:
    # one thread per process: `workers` is then the number of busy cores
    os.environ["IGL_NUM_THREADS"] = "1"
    _WORKER["q"] = _MeshQueries(V, F)


def _worker_unsigned(points: np.ndarray) -> np.ndarray:
    return _WORKER["q"].unsigned_distance(points)


def _worker_inside(points: np.ndarray) -> np.ndarray:
    return _WORKER["q"].inside(points)


class MeshOracle:
    """Signed distance to a triangle mesh (canonical units): exact unsigned distance (libigl
    AABB), side from the fast winding number (> 0.5 inside), so a residual hole or a flipped
    face only disturbs its neighbourhood. Queries of ≥ 20k points are split into chunks over
    ``workers`` processes (each builds its trees once); the result does not depend on it.
    Use as a context manager so the pool is shut down.
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, workers: int = 1,
                 progress: Progress | None = None):
        self.V = np.ascontiguousarray(V, dtype=np.float64)
        self.F = np.ascontiguousarray(F, dtype=np.int64)
        self.workers = max(1, int(workers))
        self.progress = progress
        self._local: _MeshQueries | None = None
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> MeshOracle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def _map(self, method: str, points: np.ndarray, phase: str) -> np.ndarray:
        points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(points)
        if self.workers == 1 or n < MIN_PARALLEL_POINTS:
            if self._local is None:
                self._local = _MeshQueries(self.V, self.F)
            return getattr(self._local, method)(points)
        if self._pool is None:
            import multiprocessing as mp

            # fork where there is one: no re-import of the caller's __main__ (scripts need no
            # main guard) and no interpreter start-up per worker
            start = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context(start),
                                             initializer=_worker_init, initargs=(self.V, self.F))
        chunk = max(4096, min(CHUNK_POINTS, -(-n // (4 * self.workers))))
        fn = _worker_unsigned if method == "unsigned_distance" else _worker_inside
        starts = range(0, n, chunk)
        futures = [self._pool.submit(fn, points[s:s + chunk]) for s in starts]
        out = []
        for s, fut in zip(starts, futures, strict=True):
            out.append(fut.result())
            if self.progress is not None:
                self.progress(min(s + chunk, n), n, phase)
        return np.concatenate(out)

    def unsigned_distance(self, points: np.ndarray) -> np.ndarray:
        return self._map("unsigned_distance", points, "distance")

    def inside(self, points: np.ndarray) -> np.ndarray:
        return self._map("inside", points, "sign")

    def __call__(self, points: np.ndarray) -> np.ndarray:
        d = self.unsigned_distance(points)
        return np.where(self.inside(points), -d, d)


# ---- memory budget and the stage entry -----------------------------------------------------------

def surface_area(V: np.ndarray, F: np.ndarray) -> float:
    a = V[F[:, 1]] - V[F[:, 0]]
    b = V[F[:, 2]] - V[F[:, 0]]
    return float(0.5 * np.linalg.norm(np.cross(a, b), axis=1).sum())


def estimate_bricks(resolution: int, area: float, band_voxels: float = 3.0) -> int:
    """Active bricks ≈ area × shell thickness / brick volume (capped by the grid).

    A brick is active when its centre is within ``band + 4√3 h`` of the surface, a shell of
    thickness ``2 (band + 4√3) h``; ×1.3 for curvature and the brick lattice (the bunny at
    128…512 needs ×1.0…1.15).
    """
    h = 1.0 / resolution
    shell = 2.0 * (band_voxels + 0.5 * BRICK * SQRT3) * h
    est = 1.3 * area * shell / (BRICK * h) ** 3
    return int(min(est, (resolution // BRICK) ** 3))


def estimate_memory_mb(n_faces: int, resolution: int, area: float = 6.0, band_voxels: float = 3.0,
                       workers: int = 1, engine: str = "native") -> float:
    """Peak memory of :func:`compute_sdf`, MB. ``area`` in canonical units² (6 = the cube's).

    ``native``: per candidate brick its 729 float32 samples and (brick, face) pairs (8 B each,
    ~60 a brick); per brick of the whole lattice 21 B of dense maps (far-field bounds, the
    distance transform); per face ~300 B (winding tree, snapped copies, edge table).

    ``libigl``: per active brick: int64 keys + inverse for 729 samples, float32 output, and per unique
    sample (~1.35 per cell for a shell of 8³ bricks) its int64 coords, float64 position,
    distances and temporaries (~100 B). Per face and process: libigl's AABB and winding-number
    trees plus the mesh (~600 B, measured ~400). Dense node arrays: 512 bricks × (4+8+8 B).
    """
    nb = estimate_bricks(resolution, area, band_voxels)
    base = 150e6  # interpreter, numpy, libigl
    if engine == "native":
        lattice = (resolution // BRICK) ** 3 * 21
        return (nb * (729 * 4 + 60 * 8) + lattice + n_faces * 300 + base) / 1e6
    per_brick = 729 * (8 + 8 + 8 + 4) + 1.35 * 512 * 100
    t = -(-resolution // (BRICK * TILE))
    nodes = t ** 3 * 512 * 20 * 2
    mesh = n_faces * 600 * (max(1, workers) + 1)
    return (nb * per_brick + nodes + mesh + base) / 1e6


def unsigned_mesh(F: np.ndarray) -> np.ndarray:
    """F (m, 3) and its reverse, (2m, 3): what the native kernel bakes for a shell.

    Every edge is then used equally often each way, so the kernel takes the mesh for closed,
    and the two copies' winding numbers cancel exactly (their crossings along every lattice
    line, and the tree's dipoles): w = 0 everywhere, every sign comes from the crossing walk
    with no tree query per sample, and ``|v|`` is the unsigned distance. A sheet's sign
    otherwise falls back to the tree at every sample of every brick (w ≈ ½ on both sides):
    the bench's wavy sheet (12.8 k faces, 128³) took 11.3 s of signs, 0.19 s in all this way.
    """
    return np.ascontiguousarray(np.concatenate([F, F[:, ::-1]]))


def shell_of(sparse: SparseSdf, half_voxels: float, band_voxels: float) -> SparseSdf:
    """The shell ``|d| − t/2`` (``half_voxels`` = t/2) of a grid baked with the band widened by
    ``half_voxels``; ``band_voxels`` is the shell's own band (the baked one less ``half_voxels``).

    Stored samples become ``|v| − t/2``: exact where ``|v|`` was (up to ``band + t/2 + √3``
    from the mesh, i.e. ``|v| − t/2 ≤ band + √3``), and the clamped ones ``band + √3``, still a
    lower bound and 1-Lipschitz. Far values become ``|b| − t/2``, positive and above
    ``band``, since ``|b|`` exceeded ``band + t/2``: still lower bounds of ``|d| − t/2``, rounded
    toward zero. A brick the shell's rule stores (``min |d_s| − √3/2 ≤ band``, FORMAT.md) has
    ``min |d| − √3/2 ≤ band + t/2``: the widened bake stored it. Units: canonical (``h = 1/N``).
    """
    h = sparse.voxel_size
    half = half_voxels * h

    def far(v: np.ndarray, stored: np.ndarray) -> np.ndarray:
        v = v.astype(np.float64)
        out = np.where(stored | ~np.isfinite(v), v, np.abs(v) - half)
        return round_toward_zero(out, np.float32)

    report = {**sparse.report, "shell_thickness_voxels": 2.0 * half_voxels,
              "band_voxels_baked": sparse.band_voxels, "band_voxels": float(band_voxels)}
    return SparseSdf(
        resolution=sparse.resolution, voxel_size=h, band_voxels=float(band_voxels),
        tile_child=sparse.tile_child, tile_value=far(sparse.tile_value, sparse.tile_child >= 0),
        node_coord=sparse.node_coord, node_child=sparse.node_child,
        node_value=far(sparse.node_value, sparse.node_child >= 0),
        brick_coord=sparse.brick_coord,
        brick_values=(np.abs(sparse.brick_values.astype(np.float64)) - half).astype(np.float32),
        report=report,
    )


def compute_sdf(V: np.ndarray, F: np.ndarray, cfg: Any, progress: Progress | None = None,
                path: object = "<mesh>", shell_thickness_voxels: float = 0.0) -> SparseSdf:
    """Stage 2: sparse exact SDF of a mesh in the canonical frame.

    ``V`` (n,3) float64 canonical positions (inside the unit cube), ``F`` (m,3) int64;
    ``cfg`` an :class:`~sdfbake.pipeline.config.SdfConfig` (``engine`` picks the kernel).
    ``shell_thickness_voxels`` > 0 bakes the shell ``|unsigned distance| − t/2`` instead of
    the signed distance (an open surface as a thin solid; :func:`shell_of`).
    Raises :class:`BakeError` before any work when the estimated peak memory exceeds
    ``cfg.mem_budget_mb``.
    """
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise BakeError(path, "sdf", f"expected V (n,3) and F (m,3) with m > 0, got {V.shape}, {F.shape}")
    if not np.isfinite(V).all():
        raise BakeError(path, "sdf", "vertex coordinates are not finite", hint="re-run repair")
    if F.min() < 0 or F.max() >= len(V):
        raise BakeError(path, "sdf", f"face indices outside [0, {len(V)})", hint="re-run repair")
    engine = getattr(cfg, "engine", "native")
    if engine not in ("native", "libigl"):
        raise BakeError(path, "sdf", f"unknown engine {engine!r}", hint="sdf.engine: native or libigl")
    N = int(cfg.resolution)
    workers = int(cfg.workers) or (os.cpu_count() or 1)
    half = 0.5 * float(shell_thickness_voxels)
    band = float(cfg.band_voxels) + half  # the band baked: a shell's band widened by t/2
    area = surface_area(V, F)
    baked_faces = 2 * len(F) if half > 0 and engine == "native" else len(F)  # unsigned_mesh
    est = estimate_memory_mb(baked_faces, N, area, band, workers, engine)
    if est > cfg.mem_budget_mb:
        raise BakeError(path, "sdf",
                        f"estimated {est:.0f} MB exceeds the memory budget {cfg.mem_budget_mb} MB "
                        f"at resolution {N}",
                        hint="lower sdf.resolution or raise sdf.mem_budget_mb")
    log.info("sdf: %s: %d faces, resolution %d, %s engine, %d workers, estimated %.0f MB",
             path, len(F), N, engine, workers, est)
    t0 = time.perf_counter()
    if engine == "native":
        if half > 0:
            sparse = shell_of(_bake_native(V, unsigned_mesh(F), cfg, workers, progress, path, band),
                              half, cfg.band_voxels)
        else:
            sparse = _bake_native(V, F, cfg, workers, progress, path, band)
    else:
        with MeshOracle(V, F, workers=workers, progress=progress) as oracle:
            field: Callable[[np.ndarray], np.ndarray] = oracle
            if half > 0:  # a 1-Lipschitz oracle of its own: the builder needs nothing else
                def field(p: np.ndarray) -> np.ndarray:
                    return oracle.unsigned_distance(p) - half / N
            sparse = build_sparse(field, N, cfg.band_voxels, cfg.far_min_step_voxels, progress=progress)
        if half > 0:
            sparse.report["shell_thickness_voxels"] = 2.0 * half
    sparse.report.update(seconds=round(time.perf_counter() - t0, 3), workers=workers, engine=engine,
                         estimated_mb=round(est, 1), estimated_bricks=estimate_bricks(N, area, band),
                         faces=int(len(F)))
    return sparse


def _bake_native(V: np.ndarray, F: np.ndarray, cfg: Any, workers: int,
                 progress: Progress | None, path: object, band: float) -> SparseSdf:
    """The compiled kernel (GIL released) at half-width ``band`` voxels → :class:`SparseSdf`;
    ``report`` holds its phases."""
    from sdfbake.renderer import _core

    N = int(cfg.resolution)
    if progress is not None:
        progress(0, 1, "native")
    try:
        out = _core.bake_sdf(V, F, N, band, float(cfg.far_min_step_voxels), workers)
    except ValueError as e:  # the kernel's own input checks, in words
        raise BakeError(path, "sdf", str(e)) from None
    stats = out.pop("stats")
    if progress is not None:
        progress(1, 1, "native")
    report: dict[str, Any] = {"resolution": N, "band_voxels": band, **stats,
                              "samples_stored": int(out["brick_values"].shape[0]) * 729}
    return SparseSdf(resolution=N, voxel_size=1.0 / N, band_voxels=band, report=report, **out)


# ---- file adapter --------------------------------------------------------------------------

def save_sparse(path: Path, sparse: SparseSdf) -> None:
    """``sdf_exact.npz``: the hand-over from the sdf stage to the tile stage (atomic)."""
    from sdfbake.pipeline.atomic import atomic_path

    arrays: dict[str, np.ndarray] = {}
    scalars: dict[str, Any] = {}
    for f in dataclasses.fields(sparse):
        v = getattr(sparse, f.name)
        if isinstance(v, np.ndarray):
            arrays[f.name] = v
        else:
            scalars[f.name] = v
    arrays["__scalars__"] = np.frombuffer(json.dumps(scalars, default=float).encode(), dtype=np.uint8)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def load_sparse(path: Path) -> SparseSdf:
    """The SparseSdf that :func:`save_sparse` wrote."""
    with np.load(path, allow_pickle=False) as z:
        scalars = json.loads(bytes(z["__scalars__"]).decode())
        arrays = {k: z[k] for k in z.files if k != "__scalars__"}
    return SparseSdf(**arrays, **scalars)


def sdf_file(d: Path, cfg: Any, source: str, progress: Progress | None = None) -> SparseSdf:
    """The sdf stage's file adapter: ``d/repaired.ply`` (and ``repair.json``'s path: an open
    surface bakes as a shell) → ``d/sdf_exact.npz`` and ``d/sdf.json`` (seconds, config, the
    kernel's report). ``source`` names the mesh in errors."""
    from sdfbake.pipeline.atomic import write_json
    from sdfbake.pipeline.meshio import load_mesh

    src = source
    t0 = time.perf_counter()
    V, F = load_mesh(d / "repaired.ply")
    shell = 0.0
    if json.loads((d / "repair.json").read_text()).get("report", {}).get("path") == "open":
        if cfg.open_surfaces != "shell":
            raise BakeError(src, "sdf", "repair kept an open surface, but sdf.open_surfaces is refuse",
                            "re-run the repair stage with this config")
        shell = cfg.shell_thickness_voxels
    sparse = compute_sdf(V, F, cfg, path=src, progress=progress, shell_thickness_voxels=shell)
    seconds = time.perf_counter() - t0
    save_sparse(d / "sdf_exact.npz", sparse)
    write_json(d / "sdf.json", {"seconds": seconds, "config": dataclasses.asdict(cfg),
                                **jsonable(sparse.report)})
    return sparse


def jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON values (arrays as lists, anything else as its string)."""
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
