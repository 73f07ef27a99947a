"""Stage 5, validate: prove a baked grid right against independent references.

Two families of checks, both in **world units** (reported in voxels = world / ``voxel_size``):

- *Renders.* The repaired mesh (``repaired.ply`` is in the canonical frame; ``world_from_canonical``
  maps it to world) is ray cast by Embree (Debian's libembree, from C++: :class:`ReferenceCaster`)
  with exactly the turntable's cameras
  (``turntable/render.json`` → :class:`sdfbake.renderer.camera.Camera`; its rays from the
  tracer's own camera code, :func:`camera_rays`), and
  each of our frames (traced from the grid with those cameras: hit mask, depth ``t`` along the
  unit ray, normal — what the turntable's frames hold) is compared with it: silhouette IoU,
  depth error where both hit, normal angle error.
- *Field.* ``grid.sample`` at points uniform in the grid box and near the surface is compared with
  libigl's exact signed distance of the repaired mesh: error inside the stored band,
  conservativeness (``|stored| ≤ |true| + tol``) outside it, sign errors beyond one voxel; and the
  sampled symmetric Hausdorff distance between the repaired and the original surface (what repair
  moved; reported, not judged), and between the grid's zero set and the original triangles
  (``original_hausdorff``: what a broken mesh became, holes closed by the winding number
  included; the original's points inside the solid — a part's faces inside another part, an
  internal wall — are left out of the original → zero set direction and counted; reported, not
  judged).
- *Shells* (``sdf.open_surfaces: shell``; ``sdf.json`` says ``shell_thickness_voxels`` = t): the
  field is compared with ``|unsigned distance| − t/2`` (not judged within half a voxel of the
  sheet, where trilinear samples cut the kink of ``|d|``), and the renders with the exact offset
  surface of the mesh at ``t/2`` as triangles (:func:`offset_surface`: the union of each face's
  prism, each edge's cylinder and each vertex's ball).

Pure core: :func:`reference_frame`, :func:`compare_frame`, :func:`field_check`,
:func:`sampled_hausdorff`, :func:`zero_set_hausdorff`, :func:`offset_surface`, :func:`judge`. Thin adapter: :func:`validate_result_dir` (result folder →
``validation.json`` + ``validation/diff_%03d.png`` + ``validation/panel.png``). A grid that fails
its thresholds is *not* a stage error: the file says ``passed: false`` and why, and the batch
summary flags the mesh ``invalid``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sdfbake.pipeline.atomic import atomic_dir, write_json
from sdfbake.pipeline.config import ValidateConfig
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.frames import read_world_from_canonical, to_world
from sdfbake.pipeline.grid import band_voxels, codes_in_range
from sdfbake.pipeline.workflow import read_json

log = logging.getLogger("sdfbake.validate")

STAGE = "validate"
PANEL_FRAMES = 4  # frames shown in the per-mesh panel (evenly spaced around the turntable)
DIFF_CLIP_VOXELS = 2.0  # the diff heatmap saturates at this depth error
MISMATCH_RGB = (0, 255, 255)  # silhouette XOR pixels in the heatmap (cyan)


# ---- frames -------------------------------------------------------------------------------------


@dataclass
class Frame:
    """One rendered view. ``hit`` (H, W) bool; ``depth`` (H, W) float, ray parameter ``t`` along
    the unit direction, world units (inf where not hit); ``normal`` (H, W, 3) float unit,
    world; ``rgb`` (H, W, 3) float32 in [0, 1] or None."""

    hit: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    rgb: np.ndarray | None = None


class ReferenceCaster:
    """Embree's scene of one triangle mesh, V (n, 3) world, F (m, 3), built once
    (``_core.ReferenceScene``: Debian's Embree from C++, reference.h); each cast runs on
    ``threads`` TBB threads (0: all) with the GIL released, so it overlaps Python work."""

    def __init__(self, V: np.ndarray, F: np.ndarray, threads: int = 1):
        from sdfbake.renderer import _core

        self.threads = int(threads)
        self.scene = _core.ReferenceScene(np.ascontiguousarray(V, dtype=np.float32),
                                          np.ascontiguousarray(F, dtype=np.int32))

    def render(self, camera: Any, rays: tuple[np.ndarray, np.ndarray] | None = None) -> Frame:
        """Cast the camera's pixel-centre rays (:func:`camera_rays`, or the given ``rays``:
        origins, unit directions, (H, W, 3) each): depth float32, inf where missed; the
        geometric unit normal turned toward the camera where hit, 0 elsewhere."""
        origins, dirs = rays if rays is not None else camera_rays(camera)
        h, w = origins.shape[:2]
        hit, depth, normal = self.scene.cast(np.ascontiguousarray(origins.reshape(-1, 3), dtype=np.float32),
                                             np.ascontiguousarray(dirs.reshape(-1, 3), dtype=np.float32),
                                             self.threads)
        return Frame(hit.reshape(h, w).view(bool), depth.reshape(h, w), normal.reshape(h, w, 3))


def camera_rays(camera: Any) -> tuple[np.ndarray, np.ndarray]:
    """The camera's pixel-centre rays from the tracer's camera code (``_core.camera_rays``, the
    same maths as ``Camera.rays()``, in C++): origins and unit directions, (H, W, 3) float32."""
    from sdfbake.renderer import _core

    return _core.camera_rays(tuple(map(float, camera.eye)), tuple(map(float, camera.target)),
                             tuple(map(float, camera.up)), float(camera.fov_deg), int(camera.width),
                             int(camera.height), bool(camera.orthographic), float(camera.ortho_height))


def orient_toward(normals: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Unit normals (n, 3), flipped to face against the ray directions (n, 3) (toward the camera).
    Zero normals stay zero."""
    n = np.asarray(normals, dtype=np.float64)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    flip = np.einsum("...i,...i->...", n, dirs) > 0
    return np.where(flip[..., None], -n, n)


def _cos_toward(a: np.ndarray, b: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Cosine of the angle between normals a and b (k, 3) once both are turned to face against
    the rays ``dirs`` (k, 3) (:func:`orient_toward`): 0 where either is zero."""
    a, b, dirs = (np.asarray(x, np.float64).T for x in (a, b, dirs))  # (3, k) views of the columns

    def dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]

    ab, norms = dot(a, b), np.sqrt(dot(a, a) * dot(b, b))
    flip = (dot(a, dirs) > 0) != (dot(b, dirs) > 0)
    cos = np.divide(ab, norms, out=np.zeros_like(ab), where=norms > 0)
    return np.clip(np.where(flip, -cos, cos), -1.0, 1.0)


def compare_frame(ours: Frame, ref: Frame, dirs: np.ndarray, voxel_size: float) -> tuple[dict[str, Any], np.ndarray]:
    """Metrics of one frame and its diff heatmap (H, W, 3) uint8.

    ``dirs`` (H, W, 3) are the unit ray directions (both normals are oriented toward the camera
    the same way before comparing). Depth errors are ``|t_ours − t_ref| / voxel_size``.
    """
    both = ours.hit & ref.hit
    n_union = int(np.count_nonzero(ours.hit | ref.hit))
    idx = np.flatnonzero(both)  # index gathers: several times faster than boolean masks here
    iou = float(len(idx) / n_union) if n_union else 1.0
    err = np.abs(ours.depth.ravel().take(idx).astype(np.float64) - ref.depth.ravel().take(idx)) / voxel_size
    ours_n, ref_n, d = (a.reshape(-1, 3).take(idx, axis=0) for a in (ours.normal, ref.normal, dirs))
    cosang = _cos_toward(ours_n, ref_n, d)
    angle = np.degrees(np.arccos(cosang))
    metrics = {
        "iou": iou,
        "pixels_ours": int(np.count_nonzero(ours.hit)),
        "pixels_ref": int(np.count_nonzero(ref.hit)),
        "pixels_both": int(len(idx)),
        "depth_mean_voxels": _stat(err, np.mean),
        "depth_p99_voxels": _stat(err, lambda a: np.percentile(a, 99)),
        "depth_max_voxels": _stat(err, np.max),
        "normal_mean_deg": _stat(angle, np.mean),
        "normal_p95_deg": _stat(angle, lambda a: np.percentile(a, 95)),
    }
    return metrics, _diff_heatmap_at(both.shape, idx, err, ours.hit ^ ref.hit)


def diff_heatmap(err_voxels: np.ndarray, both: np.ndarray, mismatch: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: depth error through 'inferno' (saturating at DIFF_CLIP_VOXELS) where both
    hit, cyan where only one hits, black elsewhere."""
    idx = np.flatnonzero(both)
    return _diff_heatmap_at(both.shape, idx, np.asarray(err_voxels).ravel().take(idx), mismatch)


_DIFF_LUT: np.ndarray | None = None  # 258 colours: 256 error levels, black, mismatch cyan


def _diff_heatmap_at(shape: tuple[int, ...], idx: np.ndarray, err: np.ndarray, mismatch: np.ndarray) -> np.ndarray:
    """:func:`diff_heatmap` from the errors at the flat pixel indices ``idx`` alone."""
    global _DIFF_LUT
    if _DIFF_LUT is None:
        from sdfbake.renderer.turntable import inferno

        lut = inferno(np.linspace(0.0, 1.0, 256))  # the tracer's query heat map's colours
        # a small floor so a perfect hit is still visibly "hit" (dark purple, not background black)
        _DIFF_LUT = np.vstack([lut[np.maximum(np.arange(256), 24)], [[0, 0, 0]], [MISMATCH_RGB]]).astype(np.uint8)
    code = np.full(int(np.prod(shape)), 256, dtype=np.int16)
    code[idx] = np.clip(err * (255.0 / DIFF_CLIP_VOXELS), 0, 255).astype(np.int16)
    code[np.asarray(mismatch).ravel()] = 257
    return _DIFF_LUT.take(code, axis=0).reshape(tuple(shape) + (3,))


def shade(frame: Frame, dirs: np.ndarray) -> np.ndarray:
    """A headlight Lambert image (H, W, 3) uint8 of a frame (for the panel's reference column)."""
    lam = np.clip(-np.einsum("...i,...i->...", frame.normal, dirs), 0.0, 1.0)
    g = np.where(frame.hit, 0.15 + 0.85 * lam, 0.0)
    return (np.repeat(g[..., None], 3, axis=-1) * 255).astype(np.uint8)


def summarize_frames(per_frame: list[dict[str, Any]]) -> dict[str, Any]:
    """Worst case over frames (IoU min, p99/p95/max max) plus means."""
    def worst(key: str, fn: Callable[[list[float]], float]) -> float | None:
        vals = [f[key] for f in per_frame if f[key] is not None]
        return float(fn(vals)) if vals else None

    return {
        "frames": len(per_frame),
        "iou_min": worst("iou", min),
        "iou_mean": worst("iou", np.mean),
        "depth_mean_voxels": worst("depth_mean_voxels", np.mean),
        "depth_p99_voxels": worst("depth_p99_voxels", max),
        "depth_max_voxels": worst("depth_max_voxels", max),
        "normal_mean_deg": worst("normal_mean_deg", np.mean),
        "normal_p95_deg": worst("normal_p95_deg", max),
    }


# ---- field --------------------------------------------------------------------------------------


def sample_surface(V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform by area on the mesh, and their faces' unit normals; each (n, 3)."""
    tri = V[F]  # (m, 3, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1)
    face = rng.choice(len(F), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)  # uniform barycentrics: (1 − √r1, √r1 (1 − r2), √r1 r2)
    t = tri[face]
    p = (1.0 - s)[:, None] * t[:, 0] + (s * (1.0 - r2))[:, None] * t[:, 1] + (s * r2)[:, None] * t[:, 2]
    normal = cross[face] / np.maximum(area[face], 1e-300)[:, None]
    return p, normal


def exact_signed_distance(points: np.ndarray, V: np.ndarray, F: np.ndarray,
                          shell_half: float = 0.0) -> np.ndarray:
    """Signed distance (n,) of points (n, 3) to the mesh V (m, 3), F: the magnitude is libigl's
    exact point–triangle distance, the sign the generalized winding number (inside where
    w > 1/2), negative inside. w is libigl's fast winding number (Barill et al.; its own tree,
    independent of the bake's), and libigl's exact sum wherever that is within 0.3 of 1/2: the
    fast one's error is ~1e-3 (0.003 at most on the bunny), 8× cheaper than the exact sum.
    With ``shell_half`` > 0 (world units), the shell's field instead: ``|unsigned distance| −
    shell_half`` (what a ``sdf.open_surfaces: shell`` bake stores).

    Not ``igl.signed_distance``: with winding-number signs it returns ``w · |d|`` (w unclamped:
    3 where a repaired mesh overlaps itself three times), and its pseudonormal sign assumes a
    surface without self-intersections, which repair does not guarantee.
    """
    return signed_distance_and_winding(points, V, F, shell_half)[0]


class MeshQueries:
    """libigl's queries on one mesh V, F (world), each tree built once for all of them: the
    exact squared distance (``igl.AABB``) and the fast winding number
    (``igl.FastWindingNumberBVH``). Bit for bit what ``igl.point_mesh_squared_distance`` and
    ``igl.fast_winding_number`` return, which build their tree anew on every call (the bunny's:
    0.05 and 0.08 s)."""

    def __init__(self, V: np.ndarray, F: np.ndarray):
        self.V = np.ascontiguousarray(V, np.float64)
        self.F = np.ascontiguousarray(F, np.int64)
        self._aabb: Any = None
        self._fwn: Any = None

    def squared_distance(self, P: np.ndarray) -> np.ndarray:
        import igl

        if self._aabb is None:
            self._aabb = igl.AABB()
            self._aabb.init(self.V, self.F)
        return self._aabb.squared_distance(self.V, self.F, np.ascontiguousarray(P, np.float64))[0]

    def fast_winding_number(self, P: np.ndarray) -> np.ndarray:
        import igl

        if self._fwn is None:
            self._fwn = igl.FastWindingNumberBVH()
            self._fwn.init(self.V, self.F)
        return np.asarray(self._fwn.winding_number(np.ascontiguousarray(P, np.float64)), np.float64)

    def winding_number(self, P: np.ndarray) -> np.ndarray:
        """The exact sum (no tree)."""
        import igl

        return np.asarray(igl.winding_number(self.V, self.F, np.ascontiguousarray(P, np.float64)), np.float64)


def signed_distance_and_winding(points: np.ndarray, V: np.ndarray, F: np.ndarray,
                                shell_half: float = 0.0, queries: MeshQueries | None = None
                                ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`exact_signed_distance` (n,) and the winding number (n,) its sign was read from:
    exact wherever it lies within 0.3 of 1/2, libigl's fast one (error ~1e-3) elsewhere; zeros
    for a shell (no sign). ``queries``: V, F's trees, when the caller keeps them."""
    q = queries if queries is not None else MeshQueries(V, F)
    P = np.ascontiguousarray(points, np.float64)
    d2 = q.squared_distance(P)
    if shell_half > 0:
        return np.sqrt(np.maximum(d2, 0.0)) - shell_half, np.zeros(len(P))
    w = q.fast_winding_number(P)
    near_half = np.abs(w - 0.5) < 0.3
    if near_half.any():
        w[near_half] = q.winding_number(P[near_half])
    return np.where(w > 0.5, -1.0, 1.0) * np.sqrt(np.maximum(d2, 0.0)), w


def field_check(
    sample: Callable[[np.ndarray], np.ndarray],
    V: np.ndarray,
    F: np.ndarray,
    box_lo: np.ndarray,
    box_hi: np.ndarray,
    voxel_size: float,
    band: float,
    cfg: ValidateConfig,
    rng: np.random.Generator,
    shell_half: float = 0.0,
    queries: MeshQueries | None = None,
) -> dict[str, Any]:
    """Compare ``sample(points (n, 3) world) -> (n,)`` with the exact signed distance
    (:func:`exact_signed_distance`) of the mesh V (world), F — of its shell
    ``|d| − shell_half`` when ``shell_half`` (world) > 0. ``queries``: V, F's trees
    (:class:`MeshQueries`), when the caller keeps them.

    Half of ``cfg.samples`` points are uniform in the box ``[box_lo, box_hi]``, half on the surface
    offset along the face normal by U(−band − shell_half, band + shell_half). All distances
    world units; errors reported in voxels. Conservativeness tolerance:
    ``cfg.max_field_error_voxels`` voxels. Reported apart as ``*_open``, not judged: points where
    the winding number is ambiguous (a hole's cap and rim), and in a shell the points within
    half a voxel of the sheet (the kink of ``|d|``).
    """

    n_uniform = cfg.samples // 2
    n_near = cfg.samples - n_uniform
    uniform = box_lo + rng.random((n_uniform, 3)) * (box_hi - box_lo)
    on, normal = sample_surface(V, F, n_near, rng)
    reach = band + shell_half
    near = np.clip(on + normal * rng.uniform(-reach, reach, n_near)[:, None], box_lo, box_hi)
    points = np.vstack([uniform, near])
    true, w = signed_distance_and_winding(points, V, F, shell_half, queries)
    stored = np.asarray(sample(points), dtype=np.float64)
    h = voxel_size
    # Where the winding number is neither clearly 0 nor 1 (next to a hole's rim, across the cap
    # the sign closes it with), the signed field jumps from +d to −d: trilinear samples cannot
    # follow a jump, and the interpolated sign flips within a voxel of the cap, not on it. Those
    # points are reported apart (``*_open``), not judged. A closed mesh has none. w is exact
    # wherever the fast estimate falls in (0.2, 0.8), so this split is the exact one's but
    # for points within the fast one's ~1e-3 of 0.2 or 0.8.
    # A shell's field |d| − t/2 has a V-shaped kink on the sheet, deep inside the solid, which
    # trilinear samples cut: at e voxels from a sheet that crosses the cell, the interpolated |d|
    # exceeds e by up to (1 − e)²/2 — half a voxel on the sheet, 1/8 at e = ½, 1/32 on the zero
    # set at the default t/2 = 0.75. Points within min(h/2, t/2) of the sheet are reported apart.
    if shell_half > 0:
        open_ = true + shell_half < min(0.5 * h, shell_half)
    else:
        open_ = (w > 0.2) & (w < 0.8)
    in_band = (np.abs(true) <= band) & ~open_
    err = np.abs(stored[in_band] - true[in_band]) / h
    open_band = (np.abs(true) <= band) & open_
    err_open = np.abs(stored[open_band] - true[open_band]) / h
    outside = ~in_band
    tol = cfg.max_field_error_voxels * h
    excess = (np.abs(stored[outside]) - np.abs(true[outside])) / h  # > 0: overestimates |d|
    violations = excess > cfg.max_field_error_voxels
    beyond = (np.abs(true) > h) & ~open_
    sign_wrong = (stored[beyond] < 0) != (true[beyond] < 0)
    beyond_open = (np.abs(true) > h) & open_
    sign_wrong_open = (stored[beyond_open] < 0) != (true[beyond_open] < 0)
    return {
        "samples": len(points),
        "samples_in_band": int(in_band.sum()),
        "band_voxels": band / h,
        "field_max_error_voxels": _stat(err, np.max),
        "field_rms_error_voxels": _stat(err, lambda a: np.sqrt(np.mean(a * a))),
        "samples_in_band_open": int(open_band.sum()),
        "field_max_error_open_voxels": _stat(err_open, np.max),
        "conservative_tolerance_voxels": tol / h,
        "conservative_violations": int(violations.sum()),
        "conservative_max_excess_voxels": _stat(excess, np.max),
        "sign_error_rate": float(sign_wrong.mean()) if sign_wrong.size else 0.0,
        "sign_errors": int(sign_wrong.sum()),
        "sign_errors_open": int(sign_wrong_open.sum()),
    }


def sampled_hausdorff(
    Va: np.ndarray, Fa: np.ndarray, Vb: np.ndarray, Fb: np.ndarray, n: int, rng: np.random.Generator
) -> dict[str, float]:
    """Symmetric Hausdorff distance between two surfaces, estimated from ``n`` area-uniform
    samples of each (plus their vertices) against the other's exact point–triangle distance.
    World units: ``a_to_b`` = max over a of dist(·, b), ``b_to_a`` likewise."""
    import igl

    def one_way(Vs: np.ndarray, Fs: np.ndarray, Vt: np.ndarray, Ft: np.ndarray) -> tuple[float, float]:
        p = np.vstack([sample_surface(Vs, Fs, n, rng)[0], Vs[np.unique(Fs)]])
        d2, _, _ = igl.point_mesh_squared_distance(p, Vt, Ft)
        d = np.sqrt(np.maximum(d2, 0.0))
        return float(d.max()), float(d.mean())

    a_max, a_mean = one_way(Va, Fa, Vb, Fb)
    b_max, b_mean = one_way(Vb, Fb, Va, Fa)
    return {"hausdorff": max(a_max, b_max), "a_to_b": a_max, "b_to_a": b_max,
            "mean_a_to_b": a_mean, "mean_b_to_a": b_mean}


def repair_hausdorff(V: np.ndarray, F: np.ndarray, Vo: np.ndarray, Fo: np.ndarray, n: int,
                     rng: np.random.Generator) -> dict[str, Any]:
    """How far repair moved the surface: the repaired mesh V, F against the original Vo, Fo
    (world). Where repair kept every triangle (the same F, corresponding vertices), the largest
    vertex displacement bounds the distance exactly (a point b·v of a triangle moves by
    |b·Δv| ≤ max |Δv|), and every field is that bound (``method`` "same triangles"); otherwise
    :func:`sampled_hausdorff` (``method`` "sampled")."""
    if V.shape == Vo.shape and F.shape == Fo.shape and np.array_equal(F, Fo):
        bound = float(np.linalg.norm(np.asarray(V, np.float64) - Vo, axis=1).max()) if len(V) else 0.0
        return {"hausdorff": bound, "a_to_b": bound, "b_to_a": bound, "mean_a_to_b": bound,
                "mean_b_to_a": bound, "method": "same triangles"}
    return {**sampled_hausdorff(V, F, Vo, Fo, n, rng), "method": "sampled"}


# ---- the grid's zero set against the original surface ---------------------------------------------


def zero_set_points(grid: Any, chunk: int = 4096) -> np.ndarray:
    """Points (n, 3) world of the grid's zero set: on every cell edge of every stored brick whose
    end samples differ in sign, the linear zero crossing. The trilinear field is linear along a
    cell edge, so each point lies exactly on the zero set the tracer renders; there is at least
    one in every cell the zero set crosses (spacing ≤ 1 voxel). Dequantized in chunks of
    ``chunk`` bricks; a brick face's points appear once per brick that holds it."""
    t = grid.tensors
    coords = np.asarray(grid.brick_coords, dtype=np.float64)  # (nb, 3) brick coords
    origin, h = np.asarray(grid.origin, dtype=np.float64), float(grid.voxel_size)
    out = []
    for start in range(0, grid.n_bricks, chunk):
        sl = slice(start, start + chunk)
        offset = t["brick_offset"][sl].astype(np.float64)
        scale = t["brick_scale"][sl].astype(np.float64)
        codes = np.asarray(t["brick_data"][sl])
        neg = _negative(codes, offset, scale)  # (b, 9, 9, 9) bool: the sample < 0
        for axis in range(3):
            lo = [slice(None)] * 4
            hi = [slice(None)] * 4
            lo[axis + 1], hi[axis + 1] = slice(None, -1), slice(1, None)
            idx = np.argwhere(neg[tuple(lo)] != neg[tuple(hi)])  # (k, 4): brick, i, j, k of the edge's start
            b = idx[:, 0]
            end = idx.copy()
            end[:, axis + 1] += 1
            fa = offset[b] + scale[b] * codes[tuple(idx.T)].astype(np.float64)  # world units
            fb = offset[b] + scale[b] * codes[tuple(end.T)].astype(np.float64)
            local = idx[:, 1:].astype(np.float64)
            local[:, axis] += fa / (fa - fb)
            out.append(origin + h * (8.0 * coords[start + b] + local))
    return np.vstack(out) if out else np.empty((0, 3))


def _negative(codes: np.ndarray, offset: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(b, 9, 9, 9) bool: ``offset + scale · code < 0`` for each brick's codes, without a float
    copy of the bricks (:func:`~sdfbake.pipeline.grid.codes_in_range`)."""
    return ~codes_in_range(codes, offset, scale, 0.0, np.inf)


def distance_to_zero_set(grid: Any, zero: np.ndarray, points: np.ndarray, steps: int = 6) -> np.ndarray:
    """Distance (n,) world from ``points`` (n, 3) world to the grid's zero set.

    Each point is moved by Newton steps ``q ← q − φ ∇φ / |∇φ|²`` on the trilinear field; where
    that lands on the zero set (``|φ| < 0.01`` voxel) ``|p − q|`` bounds the distance from
    above, and so does the nearest of the ``zero`` points (:func:`zero_set_points`, within a
    voxel of every zero-set point); the smaller of the two. Newton fails where the field has
    no zero nearby (a face inside the solid: the grid's zero set is not there), and the
    nearest zero point answers."""
    from scipy.spatial import cKDTree

    h = float(grid.voxel_size)
    # an unbalanced tree builds 2× faster and answers these queries as fast
    nearest = (cKDTree(zero, balanced_tree=False, compact_nodes=False).query(points)[0] if len(zero)
               else np.full(len(points), np.inf))
    q = np.array(points, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        for _ in range(steps):
            phi, g = grid.sample(q), grid.gradient(q)
            step = phi[:, None] * g / np.sum(g * g, axis=1, keepdims=True)
            q = np.where(np.isfinite(step), q - step, q)
        landed = np.abs(grid.sample(q)) < 0.01 * h
    newton = np.where(landed, np.linalg.norm(q - points, axis=1), np.inf)
    return np.minimum(nearest, newton)


# the original's queries may use the repaired mesh's trees when repair moved no vertex further
SAME_SURFACE_VOXELS = 1e-9
CLEAR_INSIDE = 0.8  # a winding number above this is clearly inside (the repair stage's threshold)
INSIDE_OFFSET_VOXELS = 0.5  # inside_solid probes this far off each side of a surface point


def inside_solid(points: np.ndarray, normals: np.ndarray, V: np.ndarray, F: np.ndarray,
                 offset: float, queries: MeshQueries | None = None) -> np.ndarray:
    """Which of the surface points (n, 3) of V, F (world) lie inside the solid the mesh bounds,
    (n,) bool: the mesh's own winding number (libigl's fast one, ~1e-3 off) is clearly more
    than ½ (> 0.8) on both sides, at ``p ± offset · normal`` (``normals`` (n, 3) unit, world).

    Such a point is no part of the solid's boundary: a face of one component inside another
    (interpenetrating parts: w = 1 and 2 on its sides), or an internal double wall (w = 1 and 1).
    A point of the boundary has w ≈ 0 on its outer side — also next to a hole (w < ½ off the
    cap) and on a flipped face (w = 1 outside, 0 inside) — and a sheet w ≈ ½ on both sides.
    ``queries``: V, F's trees (:class:`MeshQueries`), when the caller keeps them."""
    q = queries if queries is not None else MeshQueries(V, F)
    P = np.concatenate([points + offset * normals, points - offset * normals])
    w = q.fast_winding_number(P).reshape(2, -1)
    return np.all(w > CLEAR_INSIDE, axis=0)


def zero_set_hausdorff(grid: Any, V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator,
                       zero: np.ndarray | None = None, queries: MeshQueries | None = None
                       ) -> dict[str, Any]:
    """Sampled two-sided Hausdorff distance between the grid's zero set and the surface V
    (world), F — the original triangles, before repair. ``zero_to_mesh``: over ``n`` of the
    zero-set points (:func:`zero_set_points`), libigl's exact distance to the mesh;
    ``mesh_to_zero``: over ``n`` area-uniform points of the mesh, :func:`distance_to_zero_set`,
    leaving out the ``mesh_points_inside`` points that lie inside the solid
    (:func:`inside_solid`, half a voxel off each side): a face of one part inside another, or an
    internal wall, is not on the solid's boundary, and no sign could put the zero set there.
    World units, and ``*_voxels``. A hole that the winding number closes adds about its radius
    to ``zero_to_mesh`` (the cap lies across the hole); a shell's zero set lies ``t/2`` off the
    mesh. ``queries``: the trees the distances and winding numbers are read from
    (:class:`MeshQueries`; default V, F's own)."""
    h = float(grid.voxel_size)
    q = queries if queries is not None else MeshQueries(V, F)
    zero = zero_set_points(grid) if zero is None else zero
    if len(zero) == 0:
        return {"zero_set_points": 0, "hausdorff": None, "hausdorff_voxels": None}
    pick = zero if len(zero) <= n else zero[rng.choice(len(zero), n, replace=False)]
    z2m = np.sqrt(np.maximum(q.squared_distance(pick), 0.0))
    on, normal = sample_surface(V, F, n, rng)
    inside = inside_solid(on, normal, V, F, INSIDE_OFFSET_VOXELS * h, q)
    m2z = distance_to_zero_set(grid, zero, on[~inside]) if (~inside).any() else np.zeros(1)
    out = {"zero_set_points": int(len(zero)), "mesh_points": int(n), "mesh_points_inside": int(inside.sum()),
           "zero_to_mesh": float(z2m.max()), "mesh_to_zero": float(m2z.max()),
           "mean_zero_to_mesh": float(z2m.mean()), "mean_mesh_to_zero": float(m2z.mean())}
    out["hausdorff"] = max(out["zero_to_mesh"], out["mesh_to_zero"])
    lengths = ("zero_to_mesh", "mesh_to_zero", "mean_zero_to_mesh", "mean_mesh_to_zero", "hausdorff")
    out.update({f"{k}_voxels": out[k] / h for k in lengths})
    return out


# ---- the reference of a shell ---------------------------------------------------------------------


def offset_surface(V: np.ndarray, F: np.ndarray, radius: float, sides: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The reference surface of a shell bake: the boundary of ``{p : dist(p, mesh) ≤ radius}``
    (world units) as triangles Embree can cast. It is the union of closed solids — each face's
    prism (the face moved ``± radius`` along its normal), each edge's cylinder (``sides``-gon,
    capped) and each vertex's ball (an icosphere): a ray's first hit over all of their triangles
    is its first hit of the union (a triangle hit earlier would lie outside every solid).
    Inscribed polygons sit inside the round parts by at most ``radius (1 − cos(π/sides))``
    (0.08 radius at 8 sides). → V' (k, 3), F' (l, 3), about 90 triangles a face of the mesh."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    parts_v: list[np.ndarray] = []
    parts_f: list[np.ndarray] = []

    def add(Vs: np.ndarray, Fs: np.ndarray) -> None:  # Vs (s, p, 3), Fs (q, 3) per solid
        base = sum(len(v) for v in parts_v) + np.arange(len(Vs))[:, None, None] * Vs.shape[1]
        parts_v.append(Vs.reshape(-1, 3))
        parts_f.append((Fs[None] + base).reshape(-1, 3))

    tri = V[F]  # (m, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1)
    ok = length > 0
    nrm = normal[ok] / length[ok, None]
    # prisms: top 0 1 2, bottom 3 4 5
    prism = np.concatenate([tri[ok] + radius * nrm[:, None], tri[ok] - radius * nrm[:, None]], axis=1)
    walls = [[i, (i + 1) % 3, (i + 1) % 3 + 3] for i in range(3)] + [[i, (i + 1) % 3 + 3, i + 3] for i in range(3)]
    add(prism, np.array([[0, 1, 2], [3, 5, 4], *walls], np.int64))
    # cylinders around the edges: a ring at each end, its sides, and both ends capped by fans
    E = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    a, b = V[E[:, 0]], V[E[:, 1]]
    e = b - a
    keep = np.linalg.norm(e, axis=1) > 0
    a, b, e = a[keep], b[keep], e[keep] / np.linalg.norm(e[keep], axis=1, keepdims=True)
    helper = np.where((np.abs(e[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    u = np.cross(e, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(e, u)
    ang = 2 * np.pi * np.arange(sides) / sides
    ring = radius * (np.cos(ang)[None, :, None] * u[:, None] + np.sin(ang)[None, :, None] * w[:, None])
    cyl = np.concatenate([a[:, None] + ring, b[:, None] + ring], axis=1)  # (e, 2 sides, 3)
    k = np.arange(sides)
    side = np.concatenate([np.stack([k, (k + 1) % sides, (k + 1) % sides + sides], 1),
                           np.stack([k, (k + 1) % sides + sides, k + sides], 1)])
    fan = np.stack([np.zeros(sides - 2, np.int64), np.arange(2, sides), np.arange(1, sides - 1)], 1)
    add(cyl, np.concatenate([side, fan, fan[:, ::-1] + sides]))
    # balls at the vertices
    ball_v, ball_f = _unit_ball()
    used = V[np.unique(F)]
    add(used[:, None] + radius * ball_v[None], ball_f)
    return np.vstack(parts_v), np.vstack(parts_f)


def _unit_ball(subdivisions: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere of radius 1: (42, 3) vertices and (80, 3) faces at one subdivision."""
    t = (1.0 + 5**0.5) / 2.0
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], np.float64)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], np.int64)
    for _ in range(subdivisions):
        edges = np.sort(F[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
        uniq, inverse = np.unique(edges, axis=0, return_inverse=True)
        mid = len(V) + inverse.reshape(-1, 3)
        V = np.vstack([V, (V[uniq[:, 0]] + V[uniq[:, 1]]) / 2.0])
        (p, q, r), (pq, qr, rp) = F.T, mid.T
        F = np.concatenate([np.stack(f, 1) for f in ([p, pq, rp], [q, qr, pq], [r, rp, qr], [pq, qr, rp])])
    return V / np.linalg.norm(V, axis=1, keepdims=True), F


def close_holes(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference render of a mesh repaired by the winding path: V (n, 3), F (m, 3) with
    every hole capped by pymeshlab (any size), where the bake's winding-number sign closes it
    too; for holes a few voxels wide the cap lies within a fraction of a voxel of the ``w = ½``
    surface. A rim pymeshlab cannot close (non-manifold) stays open."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(V, np.float64),
                               face_matrix=np.asarray(F, np.int32)))
    try:
        ms.meshing_close_holes(maxholesize=max(3, 3 * len(F)), selfintersection=False)
    except pymeshlab.PyMeshLabException as exc:
        log.info("reference: holes left open: %s", exc)
        return V, F
    m = ms.current_mesh()
    return m.vertex_matrix().copy(), m.face_matrix().astype(np.int64)


# ---- verdict ------------------------------------------------------------------------------------


def judge(numbers: dict[str, Any], cfg: ValidateConfig) -> list[str]:
    """The reasons a grid fails (empty: it passes). A missing number is itself a reason."""
    reasons = []

    def check(key: str, bad: Callable[[float], bool], text: Callable[[float], str]) -> None:
        v = numbers.get(key)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            reasons.append(f"{key} could not be measured")
        elif bad(v):
            reasons.append(text(v))

    check("iou_min", lambda v: v < cfg.min_iou,
          lambda v: f"silhouette IoU {v:.4f} < {cfg.min_iou} (worst frame {numbers.get('iou_min_frame')})")
    check("depth_p99_voxels", lambda v: v > cfg.max_depth_p99_voxels,
          lambda v: f"depth error p99 {v:.3g} voxels > {cfg.max_depth_p99_voxels}")
    check("field_max_error_voxels", lambda v: v > cfg.max_field_error_voxels,
          lambda v: f"field error in the band {v:.3g} voxels > {cfg.max_field_error_voxels}")
    check("sign_error_rate", lambda v: v > cfg.max_sign_error_rate,
          lambda v: f"sign error rate {v:.3g} > {cfg.max_sign_error_rate} (beyond 1 voxel from the surface)")
    check("conservative_violations", lambda v: v > 0,
          lambda v: f"{v} samples outside the band overestimate |d| by > {cfg.max_field_error_voxels} voxels "
                    f"(worst {numbers.get('conservative_max_excess_voxels'):.3g})")
    return reasons


def validate(
    grid: Any,
    repaired: tuple[np.ndarray, np.ndarray],
    frames: Sequence[Frame],
    cameras: list[Any],
    cfg: ValidateConfig,
    original: tuple[np.ndarray, np.ndarray] | None = None,
    seed: int = 0,
    keep: Sequence[int] = (),
    threads: int = 1,
    frame_ids: Sequence[int] | None = None,
    shell_thickness_voxels: float = 0.0,
    render_reference: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[dict[str, Any], list[np.ndarray], dict[int, Frame]]:
    """The pure core: grid (``.sample``, ``.voxel_size``, ``.resolution``, ``.origin``,
    ``.metadata['band_voxels']``), the repaired mesh in **world** coordinates, our frames (read
    one at a time, so a lazy sequence keeps memory flat) and their cameras. Returns the numbers
    (with ``passed``/``reasons``), the diff heatmaps and the reference frames listed in ``keep``.
    ``threads``: frames compared at once (results do not depend on it). ``frame_ids``: the
    turntable frame number of each camera, as reported (default 0, 1, …).

    ``shell_thickness_voxels`` > 0: the grid is a shell bake of the mesh; the references are
    its offset (the field check against ``|d| − t/2``, the renders against :func:`offset_surface`).
    ``render_reference`` (world): the mesh Embree renders instead of ``repaired`` (for a mesh
    of the winding path, :func:`close_holes` of it).
    With ``original`` (world), the zero set is also measured against the original triangles
    (:func:`zero_set_hausdorff`: ``original_hausdorff``, reported, not judged)."""
    if len(frames) != len(cameras):
        raise ValueError(f"{len(frames)} frames but {len(cameras)} cameras")
    V, F = repaired
    h = float(grid.voxel_size)
    shell_half = 0.5 * shell_thickness_voxels * h
    lo = np.asarray(grid.origin, dtype=np.float64)
    hi = lo + h * grid.resolution
    band = float(band_voxels(grid)) * h

    if render_reference is None:
        render_reference = offset_surface(V, F, shell_half) if shell_half > 0 else (V, F)
    caster = ReferenceCaster(*render_reference)
    ids = list(frame_ids) if frame_ids is not None else list(range(len(cameras)))

    def one(i: int) -> tuple[dict[str, Any], np.ndarray, Frame]:
        rays = camera_rays(cameras[i])
        ref = caster.render(cameras[i], rays)
        metrics, diff = compare_frame(frames[i], ref, rays[1], h)
        return {"frame": int(ids[i]), **metrics}, diff, ref

    def mesh_checks() -> tuple[dict[str, Any], dict[str, float]]:
        """The field against libigl and the Hausdorff distances: one seeded stream, the field's
        points first, then the original's."""
        out: dict[str, Any] = {}
        took: dict[str, float] = {}
        rng = np.random.default_rng(seed)
        t = time.perf_counter()
        repaired_q = MeshQueries(V, F)
        out.update(field_check(grid.sample, V, F, lo, hi, h, band, cfg, rng, shell_half, repaired_q))
        out["shell_thickness_voxels"] = float(shell_thickness_voxels)
        took["field"] = time.perf_counter() - t
        if original is not None:
            t = time.perf_counter()
            n = max(1000, cfg.samples // 2)
            hd = repair_hausdorff(V, F, original[0], original[1], n, rng)
            out["repair_hausdorff"] = {**hd, **{f"{k}_voxels": v / h for k, v in hd.items() if k != "method"}}
            out["repair_hausdorff_voxels"] = hd["hausdorff"] / h
            took["repair_hausdorff"] = time.perf_counter() - t
            t = time.perf_counter()
            # where repair kept the surface (its triangles, no vertex moved by more than
            # SAME_SURFACE_VOXELS), the repaired mesh's trees serve the original's queries: its
            # distances differ by at most that bound, its winding numbers as little
            same = hd["method"] == "same triangles" and hd["hausdorff"] <= SAME_SURFACE_VOXELS * h
            zh = zero_set_hausdorff(grid, original[0], original[1], n, rng,
                                    queries=repaired_q if same else None)
            zh["queried_mesh"] = "repaired" if same else "original"
            out["original_hausdorff"] = zh
            out["original_hausdorff_voxels"] = zh["hausdorff_voxels"]
            took["original_hausdorff"] = time.perf_counter() - t
        return out, took

    phases: dict[str, float] = {}
    t_phase = time.perf_counter()
    per_frame, diffs, refs = [], [], {}
    # With 2 threads or more the mesh checks run on a thread of their own beside the frames: the
    # frames' Embree casts and traces release the GIL, libigl holds it (but runs on every core).
    # Results do not depend on the interleaving. (In a forked child instead, the whole took
    # longer on 2 cores, libigl on all of them or on one: bunny 2.4–3.4 s against 2.1–2.4 s.)
    with ThreadPoolExecutor(max(1, threads) + (threads > 1)) as pool:
        mesh = pool.submit(mesh_checks) if threads > 1 else None  # first: a worker of its own
        for i, (metrics, diff, ref) in enumerate(pool.map(one, range(len(cameras)))):
            per_frame.append(metrics)
            diffs.append(diff)
            if i in keep:
                refs[i] = ref
        frames_s = time.perf_counter() - t_phase
        mesh_numbers, mesh_checks_s = mesh.result() if mesh is not None else mesh_checks()
    numbers: dict[str, Any] = summarize_frames(per_frame)
    if per_frame:
        numbers["iou_min_frame"] = per_frame[int(np.argmin([f["iou"] for f in per_frame]))]["frame"]
    numbers.update(mesh_numbers)
    phases["checks"] = time.perf_counter() - t_phase
    numbers["seconds_by_phase"] = phases
    # each check's own wall seconds; with threads > 1 the frames overlap the others
    numbers["seconds_by_check"] = {"frames": frames_s, **mesh_checks_s}
    numbers["voxel_size"] = h
    numbers["resolution"] = int(grid.resolution)
    numbers["per_frame"] = per_frame
    reasons = judge(numbers, cfg)
    numbers["passed"] = not reasons
    numbers["reasons"] = reasons
    return numbers, diffs, refs


def _stat(a: np.ndarray, fn: Callable[[np.ndarray], Any]) -> float | None:
    return float(fn(a)) if a.size else None


# ---- file adapter ---------------------------------------------------------------------------------


def cameras_from_render_json(render: dict[str, Any]) -> list[Any]:
    """The turntable's cameras, in frame order: ``render['per_frame'][i]['camera']`` (or a
    ``render['cameras']`` list), each a dict of :class:`Camera` fields."""
    from sdfbake.renderer.camera import Camera

    names = {f.name for f in dataclasses.fields(Camera)}
    if "per_frame" in render:
        entries = [f["camera"] for f in sorted(render["per_frame"], key=lambda f: f["frame"])]
    else:
        entries = render.get("cameras", [])
    cams = []
    for c in entries:
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in c.items() if k in names}
        cams.append(Camera(**kw))
    return cams


def read_frame_exr(path: Path) -> Frame:
    """Our frame from the turntable's EXR: channels R, G, B, Z, N.x, N.y, N.z (+ queries).

    A pixel is a hit where Z is finite and positive (the tracer writes +inf on a miss). RGB holds
    display values in [0, 1]."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise BakeError(path, STAGE, f"cannot open the frame: {oiio.geterror()}")
    try:
        spec = inp.spec()
        names = list(spec.channelnames)
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
    finally:
        inp.close()
    if pixels is None:
        raise BakeError(path, STAGE, "cannot read the frame's pixels")
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)

    def ch(*want: str) -> np.ndarray:
        missing = [c for c in want if c not in names]
        if missing:
            raise BakeError(path, STAGE, f"the frame has no {missing[0]!r} channel (has {', '.join(names)})")
        idx = [names.index(c) for c in want]
        return pixels[..., idx[0]] if len(idx) == 1 else pixels[..., idx]

    z = ch("Z")
    hit = np.isfinite(z) & (z > 0) & (z < 1e30)
    return Frame(hit, np.where(hit, z, np.inf), ch("N.x", "N.y", "N.z"), ch("R", "G", "B"))


class TracedFrames(Sequence):
    """Our frames, traced from the grid on access with the turntable's cameras and mode (one in
    memory at a time; the tracer runs on the calling thread, so frames overlap in threads). The
    tracer is deterministic: these are the depth, normals and masks the turntable's frames
    hold, bit for bit, whichever outputs the turntable wrote."""

    def __init__(self, grid: Any, cameras: list[Any], mode: str = "frustum"):
        self.grid, self.cameras, self.mode = grid, cameras, mode

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, i: int) -> Frame:  # type: ignore[override]
        from sdfbake.renderer.turntable import render

        r = render(self.grid, self.cameras[i], mode=self.mode, threads=1)
        hit = r.mask.astype(bool)
        return Frame(hit, np.where(hit, r.depth, np.inf), r.normal, r.rgb)

    def shaded(self, i: int, ao: bool, samples: int) -> np.ndarray:
        """Frame i's 8-bit colours as the turntable shades (AO, anti-aliasing) and writes them."""
        from sdfbake.renderer.turntable import render

        return render(self.grid, self.cameras[i], mode=self.mode, ao=ao, samples=samples, rgb8=True).rgb8


PANEL_TITLES = ("ours (sphere tracer)", "mesh reference (Embree)", "difference: depth error, voxels")
PANEL_GAP = 4  # white pixels between cells
PANEL_TITLE_PX = 24  # the strip of column titles above the rows
PANEL_SCALE_PX = 40  # the strip below the rows: the difference's colour bar and its key
PANEL_BAR_PX = 12  # the colour bar's height
PANEL_BAR_PAD = 16  # the colour bar's margin left and right within the difference column
PANEL_FONT_PX = 13


def _panel_font(size: int = PANEL_FONT_PX) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)  # Pillow's bundled font (needs FreeType)
    except (TypeError, OSError, ImportError):
        return ImageFont.load_default()


def diff_scale_bar(width: int, height: int = PANEL_BAR_PX) -> np.ndarray:
    """(height, width, 3) uint8: the colours :func:`diff_heatmap` gives a depth error rising
    linearly from 0 (left) to DIFF_CLIP_VOXELS voxels (right) — its colour bar, made by the
    heat map itself so the two cannot disagree."""
    ramp = np.linspace(0.0, DIFF_CLIP_VOXELS, max(1, width))[None, :]
    row = diff_heatmap(ramp, np.ones_like(ramp, bool), np.zeros_like(ramp, bool))
    return np.repeat(row, height, axis=0)


def panel_image(ours: list[np.ndarray], refs: list[np.ndarray], diffs: list[np.ndarray], cell: int = 256) -> np.ndarray:
    """(H, W, 3) uint8: a strip of column titles (ours | mesh reference | difference), rows of
    those three images, each resized to ``cell`` pixels high with PANEL_GAP white pixels
    between, and a strip under the difference column with its colour bar in voxels (0 to
    DIFF_CLIP_VOXELS, saturating), and under the middle column the key of its other colours
    (cyan: only one of the two hits; black: neither). Cheap: the text is Pillow's bundled font."""
    from PIL import Image, ImageDraw

    def fit(a: np.ndarray) -> np.ndarray:
        h, w = a.shape[:2]
        return np.asarray(Image.fromarray(a).resize((max(1, round(w * cell / h)), cell), Image.BILINEAR))

    rows = []
    for a, b, c in zip(ours, refs, diffs, strict=True):
        cells = [fit(a), fit(b), fit(c)]
        gap = np.full((cell, PANEL_GAP, 3), 255, np.uint8)
        rows.append(np.hstack([cells[0], gap, cells[1], gap, cells[2]]))
    body = []
    for r in rows:
        body += [r, np.full((PANEL_GAP, r.shape[1], 3), 255, np.uint8)]
    body_img = np.vstack(body[:-1])
    col_w = fit(diffs[0]).shape[1] if diffs else cell
    width = body_img.shape[1]
    panel = np.full((PANEL_TITLE_PX + body_img.shape[0] + PANEL_SCALE_PX, width, 3), 255, np.uint8)
    panel[PANEL_TITLE_PX:PANEL_TITLE_PX + body_img.shape[0]] = body_img

    # ---- the scale strip: text first, then the bar pasted as pixels (its colours exact)
    x0 = 2 * (col_w + PANEL_GAP) + PANEL_BAR_PAD
    bar_w = max(1, col_w - 2 * PANEL_BAR_PAD)
    y_bar = PANEL_TITLE_PX + body_img.shape[0] + 4
    img = Image.fromarray(panel)
    draw = ImageDraw.Draw(img)
    font = _panel_font()
    for k, title in enumerate(PANEL_TITLES):
        cx = k * (col_w + PANEL_GAP) + col_w / 2
        draw.text((cx, PANEL_TITLE_PX / 2), title, fill=(0, 0, 0), font=font, anchor="mm")
    y_ticks = y_bar + PANEL_BAR_PX + 2
    for v in np.arange(0.0, DIFF_CLIP_VOXELS + 1e-9, 0.5):
        x = x0 + v / DIFF_CLIP_VOXELS * (bar_w - 1)
        draw.line([(x, y_bar + PANEL_BAR_PX), (x, y_bar + PANEL_BAR_PX + 2)], fill=(0, 0, 0))
        label = f"{v:g}+" if v >= DIFF_CLIP_VOXELS else f"{v:g}"  # the bar saturates there
        draw.text((x, y_ticks + 1), label, fill=(0, 0, 0), font=font, anchor="mt")
    # the key of the difference's two other colours, under the middle column
    kx = col_w + PANEL_GAP + PANEL_BAR_PAD
    for y, rgb, text in ((y_bar, MISMATCH_RGB, "one hit only"), (y_ticks + 4, (0, 0, 0), "no hit")):
        draw.rectangle([kx, y, kx + PANEL_BAR_PX, y + PANEL_BAR_PX], fill=rgb)
        draw.text((kx + PANEL_BAR_PX + 6, y + PANEL_BAR_PX / 2), text, fill=(0, 0, 0), font=font, anchor="lm")
    out = np.asarray(img).copy()
    out[y_bar:y_bar + PANEL_BAR_PX, x0:x0 + bar_w] = diff_scale_bar(bar_w)
    return out


def validate_result_dir(result_dir: str | Path, cfg: ValidateConfig | None = None,
                  source: str | Path | None = None, threads: int = 1) -> dict[str, Any]:
    """Validate ``result_dir`` (= ``results/<name>``): read the grid, the repaired mesh, the
    original (``source``, default: the one repair.json names) and the turntable; write
    ``validation.json``, ``validation/diff_%03d.png`` and ``validation/panel.png`` (the folder
    replaced whole); return what ``validation.json`` holds (``passed``, ``reasons``,
    ``seconds`` and every number)."""
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.pipeline.meshio import load_mesh

    cfg = cfg or ValidateConfig()
    d = Path(result_dir)
    t0 = time.perf_counter()
    for need in ("sdf.safetensors", "repaired.ply", "repair.json", "turntable/render.json"):
        if not (d / need).exists():
            raise BakeError(d / need, STAGE, "missing input", "run the earlier stages first")
    repair = json.loads((d / "repair.json").read_text())
    render = json.loads((d / "turntable" / "render.json").read_text())
    grid = load_grid(d / "sdf.safetensors")
    wfc = grid.metadata.get("world_from_canonical", repair.get("world_from_canonical"))
    wfc = read_world_from_canonical(wfc)
    Vc, F = load_mesh(d / "repaired.ply")
    V = to_world(Vc, wfc)
    original = None
    source = source or repair.get("source")
    try:
        original = load_mesh(source) if source else None
    except BakeError as exc:  # the source may have moved since the bake: report, don't fail
        log.warning("original mesh unavailable, no Hausdorff distance: %s", exc)
    every_camera = cameras_from_render_json(render)
    ids = compared_frames(len(every_camera), cfg.frames)
    cameras = [every_camera[i] for i in ids]
    frames = TracedFrames(grid, cameras, render.get("mode", "frustum"))
    pick = sorted(set(np.linspace(0, len(cameras), PANEL_FRAMES, endpoint=False).astype(int).tolist()))
    shell = float((read_json(d / "sdf.json") or {}).get("shell_thickness_voxels") or 0.0)
    t_inputs = time.perf_counter() - t0
    reference = close_holes(V, F) if repair.get("report", {}).get("path") == "winding" else None
    numbers, diffs, refs = validate(grid, (V, F), frames, cameras, cfg, original, keep=pick,
                                    threads=threads, frame_ids=ids, shell_thickness_voxels=shell,
                                    render_reference=reference)

    t_images = time.perf_counter()
    shading = {"ao": bool(render.get("ambient_occlusion", True)), "samples": int(render.get("samples", 1))}
    from sdfbake.renderer.turntable import write_png

    # the folder replaces the old one whole once every image is written: it never mixes two
    # validations (fewer frames leave no old diffs), and a failure leaves the old one as it was
    with atomic_dir(d / "validation") as vdir, ThreadPoolExecutor(max(1, threads)) as pool:
        # zlib and the tracer release the GIL
        writes = [pool.submit(write_png, vdir / f"diff_{fi:03d}.png", img)
                  for fi, img in zip(ids, diffs, strict=True)]
        if cameras:
            ours_imgs = list(pool.map(lambda i: _shaded_frame(d / "turntable", ids[i], frames, i, shading), pick))
            ref_imgs = [shade(refs[i], camera_rays(cameras[i])[1]) for i in pick]
            write_png(vdir / "panel.png", panel_image(ours_imgs, ref_imgs, [diffs[i] for i in pick]))
        for w in writes:
            w.result()
    numbers["seconds_by_phase"].update(inputs=t_inputs, images=time.perf_counter() - t_images)
    seconds = time.perf_counter() - t0
    bake = read_json(d / "bake.json") or {}
    # what produced the grid and its turntable, to put the validation cost in proportion
    render_s = render.get("seconds", render.get("total_seconds"))
    produce_s = _sum(bake.get("seconds", {}).get(k) for k in ("sdf", "tile", "vdb")) + _sum([render_s])
    result = {
        "passed": numbers.pop("passed"),
        "reasons": numbers.pop("reasons"),
        "seconds": seconds,
        "seconds_inputs": t_inputs,
        "threads": threads,
        "bake_render_seconds": produce_s or None,
        "cost_ratio": seconds / produce_s if produce_s else None,
        "panel": "validation/panel.png" if cameras else None,
        "config": dataclasses.asdict(cfg),
        **numbers,
    }
    write_json(d / "validation.json", result)
    log.info("%s: %s (%.1f s)%s", d.name, "passed" if result["passed"] else "FAILED", seconds,
             "".join(f"\n  {r}" for r in result["reasons"]))
    return result



def _shaded_frame(turntable_dir: Path, frame_id: int, frames: TracedFrames, i: int,
                  shading: dict[str, Any]) -> np.ndarray:
    """(H, W, 3) uint8: turntable frame ``frame_id`` as the turntable shaded it: its PNG when
    the turntable wrote one (the folder is replaced whole, so it is this render's), else traced
    again with the same shading."""
    png = turntable_dir / f"frame_{frame_id:03d}.png"
    if png.exists():
        from PIL import Image

        try:
            with Image.open(png) as im:
                return np.asarray(im.convert("RGB"))
        except OSError:
            log.warning("%s: unreadable, the panel traces the frame again", png)
    return frames.shaded(i, **shading)


def compared_frames(n_frames: int, wanted: int) -> list[int]:
    """The turntable frames validation compares: ``wanted`` of ``n_frames`` evenly spaced from
    frame 0 (all of them when ``wanted`` is 0 or at least ``n_frames``)."""
    if wanted <= 0 or wanted >= n_frames:
        return list(range(n_frames))
    return sorted(set(np.floor(np.arange(wanted) * n_frames / wanted).astype(int).tolist()))


def _sum(values: Any) -> float:
    return float(sum(v for v in values if isinstance(v, (int, float))))
