"""Cameras shared by the tracer and the reference ray caster (validation), so both see the same rays.

Turntable orbits: :func:`orbit` (a bounding sphere) and :func:`framed_orbit` (each frame fitted to a
point set); renderer/turntable.py renders them.

Conventions (world units, right-handed, y up):
- A camera looks from ``eye`` towards ``target``; ``forward = normalize(target - eye)``,
  ``right = normalize(cross(forward, up))``, ``true_up = cross(right, forward)``.
- Pixel (px, py), px to the right, py **down**, is sampled at its centre. With
  ``sx = (2 (px + 0.5) / W - 1) * aspect`` and ``sy = 1 - 2 (py + 0.5) / H`` (aspect = W / H):
  - perspective: origin = eye, direction = normalize(forward + tan(fov/2) (sx right + sy true_up));
  - orthographic: origin = eye + (ortho_height / 2) (sx right + sy true_up), direction = forward.
- Depth is the ray parameter ``t`` along the unit direction (distance from the ray origin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_deg: float = 35.0  # vertical field of view (perspective)
    width: int = 512
    height: int = 512
    orthographic: bool = False
    ortho_height: float = 1.0  # world height of the view (orthographic)

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(forward, right, true_up), each (3,) float64 unit vectors."""
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (self.eye, self.target, self.up))
        forward = target - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up)
        n = np.linalg.norm(right)
        if n < 1e-12:  # looking along `up`: pick any perpendicular
            right = np.cross(forward, [1.0, 0.0, 0.0] if abs(forward[0]) < 0.9 else [0.0, 0.0, 1.0])
            n = np.linalg.norm(right)
        right /= n
        return forward, right, np.cross(right, forward)

    def pixel_angle(self) -> float:
        """Angle subtended by one pixel at the image centre, radians (perspective)."""
        return 2.0 * math.tan(math.radians(self.fov_deg) / 2.0) / self.height

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Origins and unit directions, each (H, W, 3) float64, pixel centres, row py = 0 at the top."""
        forward, right, true_up = self.basis()
        aspect = self.width / self.height
        sx = ((np.arange(self.width) + 0.5) / self.width * 2.0 - 1.0) * aspect  # (W,)
        sy = 1.0 - (np.arange(self.height) + 0.5) / self.height * 2.0  # (H,)
        eye = np.asarray(self.eye, dtype=np.float64)
        shape = (self.height, self.width, 3)
        # separable: a per-column and a per-row term, summed once into the (H, W, 3) result
        if self.orthographic:
            half = self.ortho_height / 2.0
            origins = np.add((eye + half * sy[:, None] * true_up)[:, None, :],
                             (half * sx[:, None] * right)[None, :, :])
            dirs = np.empty(shape)
            dirs[...] = forward
        else:
            k = math.tan(math.radians(self.fov_deg) / 2.0)
            dirs = np.add((forward + k * sy[:, None] * true_up)[:, None, :], (k * sx[:, None] * right)[None, :, :])
            dirs /= np.sqrt(np.einsum("ijk,ijk->ij", dirs, dirs))[..., None]
            origins = np.empty(shape)
            origins[...] = eye
        return origins, dirs


def orbit(
    center: np.ndarray | tuple[float, float, float],
    radius: float,
    frames: int,
    elevation_deg: float = 20.0,
    fov_deg: float = 35.0,
    size: int = 512,
) -> list[Camera]:
    """``frames`` cameras circling ``center`` about +y, framing a sphere of ``radius``.

    Frame 0 looks along −z; azimuth grows by 360°/frames. The distance is chosen so the
    bounding sphere fills the vertical field of view with a 10% margin.
    """
    center = np.asarray(center, dtype=np.float64)
    dist = 1.1 * radius / math.sin(math.radians(fov_deg) / 2.0)
    el = math.radians(elevation_deg)
    cams = []
    for f in range(frames):
        az = 2.0 * math.pi * f / frames
        offset = dist * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        eye = center + offset
        cams.append(Camera(tuple(eye), tuple(center), (0.0, 1.0, 0.0), fov_deg, size, size))
    return cams


def framed_orbit(
    points: np.ndarray,
    frames: int,
    elevation_deg: float = 20.0,
    fov_deg: float = 35.0,
    size: int = 512,
    fill: float = 0.85,
) -> list[Camera]:
    """``frames`` cameras circling ``points`` about +y, each framed to fit them.

    ``points`` (n, 3) world: the object, or its convex hull's vertices (the image of a convex
    hull's vertices bounds the image of the object). Frame f looks along azimuth 360°·f/frames
    (frame 0 along −z) at ``elevation_deg``; its eye and target are moved so that the points'
    image is centred and spans ``fill`` of the frame's width or height, whichever binds (the
    perspective image of a point set is fitted exactly, not through a bounding sphere).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError("framed_orbit: no points to frame")
    if not 0.0 < fill < 1.0:
        raise ValueError(f"framed_orbit: fill must be in (0, 1), got {fill}")
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    q = pts - centre
    radius = max(float(np.sqrt((q * q).sum(axis=1).max())), 1e-12)
    if frames <= 0:
        return []
    k = math.tan(math.radians(fov_deg) / 2.0)
    el = math.radians(elevation_deg)
    # every frame at once, one row each (the same float operations as frame by frame)
    backs, fwds, rights, ups = [], [], [], []
    for f in range(frames):
        az = 2.0 * math.pi * f / frames
        back = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        fwd, right, up = Camera(tuple(back), (0.0, 0.0, 0.0)).basis()
        backs.append(back), fwds.append(fwd), rights.append(right), ups.append(up)
    # (frames, n) camera-frame coordinates about the centre
    x = np.stack([q @ r for r in rights])
    y = np.stack([q @ u for u in ups])
    z = np.stack([q @ w for w in fwds])
    shift = np.zeros((frames, 2))  # each target's offset in (right, up), world units
    dist = np.full(frames, radius / math.sin(math.atan(k * fill)))  # the bounding sphere's fit: an upper bound
    for _ in range(4):
        dist = _fit_distances(x - shift[:, :1], y - shift[:, 1:], z, k, fill, dist)
        depth = z + dist[:, None]
        sx, sy = (x - shift[:, :1]) / (depth * k), (y - shift[:, 1:]) / (depth * k)
        # centre the image: move the view so the extremes are symmetric (small moves)
        shift[:, 0] += 0.5 * (sx.max(axis=1) + sx.min(axis=1)) * dist * k
        shift[:, 1] += 0.5 * (sy.max(axis=1) + sy.min(axis=1)) * dist * k
    dist = _fit_distances(x - shift[:, :1], y - shift[:, 1:], z, k, fill, dist)
    cams = []
    for f in range(frames):
        target = centre + shift[f, 0] * rights[f] + shift[f, 1] * ups[f]
        eye = target + dist[f] * backs[f]
        cams.append(Camera(tuple(eye), tuple(target), (0.0, 1.0, 0.0), fov_deg, size, size))
    return cams


def _fit_distances(x: np.ndarray, y: np.ndarray, z: np.ndarray, k: float, fill: float, hi: np.ndarray) -> np.ndarray:
    """Per row (one frame each), the eye distance D at which max(|x|, |y|) / ((z + D) k) = fill:
    points (x, y, z) (frames, n) in a camera frame about the target (z along the view), square
    image, tan(fov/2) = k; hi (frames,) a far D to start from. The ratio falls as D grows (every
    z + D > 0), so bisection between a near D and a far one, all rows in step."""
    need = np.maximum(np.abs(x), np.abs(y))
    lo = np.maximum(0.0, (-z).max(axis=1)) * (1 + 1e-9) + 1e-12  # the eye in front of every point
    hi = np.maximum(hi, lo * 2.0)
    while True:
        far = (need / ((z + hi[:, None]) * k)).max(axis=1) > fill
        if not far.any():
            break
        hi = np.where(far, hi * 2.0, hi)
    for _ in range(40):  # to 1e-12 of the bracket
        mid = 0.5 * (lo + hi)
        near = (need / ((z + mid[:, None]) * k)).max(axis=1) > fill
        lo, hi = np.where(near, mid, lo), np.where(near, hi, mid)
    return hi
