"""The numpy statement of the tile stage's quantization (``_core.quantize_bricks`` must agree
with it bit for bit): per-brick affine codes, and the measured errors and surface shifts.

Slow and obvious on purpose; tests/test_tile.py runs the compiled core against it.
"""

from __future__ import annotations

import numpy as np

BRICK = 8
BRICK_SAMPLES = 9
# An edge makes at most this angle with the surface normal (|Δd| ≥ h/2 along it) to count as
# a well-conditioned crossing.
CONDITIONED_EDGE_MIN_SLOPE = 0.5


def quantize_bricks(
    exact: np.ndarray, code_max: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Per-brick affine codes for ``exact`` (m, 729) float64 world distances.

    The code lattice is placed so that zero falls half-way between two codes (``offset =
    -(k + 1/2)·scale``, one code of the range spent on it): the rounding boundary near the
    surface is then zero itself, so nearest-code rounding keeps every sample's sign and errs by
    ≤ scale/2. The float32 map still brackets the values (``offset ≤ min``, ``offset +
    scale·code_max ≥ max`` in float64). Where float32 rounding of the map moves that boundary
    off zero, a code with the wrong sign moves one code toward its side (still within one
    ``scale``). Returns (codes (m, 729) int64, offset (m,) float32, scale (m,) float32, number
    of such fixes).
    """
    lo = exact.min(axis=1)
    hi = exact.max(axis=1)
    step = (hi - lo) / (code_max - 1)
    flat = step == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.ceil(-lo / np.where(flat, 1.0, step) - 0.5)
    offset = np.where(flat, lo, -(k + 0.5) * step).astype(np.float32)
    above = offset.astype(np.float64) > lo
    offset[above] = np.nextafter(offset[above], np.float32(-np.inf))
    off64 = offset.astype(np.float64)
    scale = np.where(flat, 0.0, step).astype(np.float32)
    for _ in range(8):
        short = off64 + scale.astype(np.float64) * code_max < hi
        if not short.any():
            break
        scale[short] = np.nextafter(scale[short], np.float32(np.inf))
    sc64 = scale.astype(np.float64)[:, None]
    stored = sc64 > 0
    codes = np.where(stored, np.rint((exact - off64[:, None]) / np.where(stored, sc64, 1.0)), 0.0)
    codes = np.clip(codes, 0, code_max).astype(np.int64)
    negative = exact < 0
    fixes = 0
    for _ in range(4):
        deq = off64[:, None] + sc64 * codes
        up = ~negative & (deq < 0)
        down = negative & (deq >= 0)
        n_bad = int(up.sum() + down.sum())
        if n_bad == 0:
            break
        fixes += n_bad
        codes = np.clip(codes + up - down, 0, code_max)
    return codes, offset, scale, fixes


class ErrorAccumulator:
    """Running max/RMS error and surface-shift statistics over chunks of bricks."""

    def __init__(self, voxel_size: float):
        self.h = voxel_size
        self.max_err = 0.0
        self.sum_sq = 0.0
        self.n = 0
        self.shift_normal = 0.0
        self.shift_edge = 0.0
        self.shift_edge_all = 0.0
        self.edges = 0
        self.fixes = 0
        self.sign_errors = 0
        self.flat = 0

    def add(
        self,
        exact: np.ndarray,
        offset: np.ndarray,
        scale: np.ndarray,
        codes: np.ndarray,
        fixes: int,
    ) -> None:
        m = exact.shape[0]
        deq = offset.astype(np.float64)[:, None] + scale.astype(np.float64)[:, None] * codes
        err = np.abs(deq - exact) / self.h
        if err.size:
            self.max_err = max(self.max_err, float(err.max()))
        self.sum_sq += float(np.square(err).sum())
        self.n += err.size
        self.fixes += fixes
        self.flat += int((scale == 0).sum())
        self.sign_errors += int(((exact < 0) != (deq < 0)).sum())
        shape = (m, BRICK_SAMPLES, BRICK_SAMPLES, BRICK_SAMPLES)
        a, b = exact.reshape(shape), deq.reshape(shape)
        for axis in (1, 2, 3):
            a0, a1 = _edge_ends(a, axis)
            b0, b1 = _edge_ends(b, axis)
            crossing = (a0 < 0) != (a1 < 0)
            if not crossing.any():
                continue
            a0, a1, b0, b1 = a0[crossing], a1[crossing], b0[crossing], b1[crossing]
            # signs are kept, so b0 - b1 is nonzero wherever a0 - a1 changes sign
            t_exact = a0 / (a0 - a1)
            t_quant = b0 / (b0 - b1)
            shift = np.abs(t_quant - t_exact)  # edge lengths (= voxels)
            slope = np.abs(a1 - a0) / self.h
            self.edges += int(shift.size)
            self.shift_edge_all = max(self.shift_edge_all, float(shift.max()))
            self.shift_normal = max(self.shift_normal, float((shift * slope).max()))
            conditioned = slope >= CONDITIONED_EDGE_MIN_SLOPE
            if conditioned.any():
                self.shift_edge = max(self.shift_edge, float(shift[conditioned].max()))

    def stats(self) -> dict:
        """The core's stats dict (``_core.quantize_bricks``), from this accumulator."""
        return {"max_err": self.max_err, "sum_sq": self.sum_sq, "samples": self.n,
                "shift_normal": self.shift_normal, "shift_edge": self.shift_edge,
                "shift_edge_all": self.shift_edge_all, "edges": self.edges, "fixes": self.fixes,
                "sign_errors": self.sign_errors, "flat": self.flat}


def _edge_ends(a: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    lo = [slice(None)] * a.ndim
    hi = [slice(None)] * a.ndim
    lo[axis] = slice(0, BRICK)
    hi[axis] = slice(1, BRICK_SAMPLES)
    return a[tuple(lo)], a[tuple(hi)]
