"""Numerically careful conversions shared by the stages."""

from __future__ import annotations

import numpy as np


def round_toward_zero(values: np.ndarray, dtype: type[np.floating]) -> np.ndarray:
    """float64 → ``dtype`` with ``|out| ≤ |in|``: a conservative far-field bound must never grow
    when it is rounded. ±inf and NaN pass through; float16 overflow becomes ±65504."""
    values = np.asarray(values, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        out = values.astype(dtype)
        grew = np.isfinite(values) & (np.abs(out.astype(np.float64)) > np.abs(values))
    out[grew] = np.nextafter(out[grew], dtype(0))
    return out
