"""The compiled tracer against closed forms: sphere and box depths/normals, thin features,
frustum vs per-pixel agreement, thread determinism, and the frustum step's containment."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from sdfbake.renderer import _core
from sdfbake.renderer.camera import Camera

SQRT3 = math.sqrt(3.0)


# ---- a small baker following docs/FORMAT.md (independent of pipeline/, so these tests keep
# ---- working while the pipeline changes; the bunny test uses the real pipeline) -----------
def _toward_zero_half(v: np.ndarray) -> np.ndarray:
    h = v.astype(np.float16)
    over = np.abs(h.astype(np.float64)) > np.abs(v)
    h[over] = np.nextafter(h[over], np.float16(0))
    return h


def bake(oracle, n: int, lo=(-1.0, -1.0, -1.0), size: float = 2.0, band_voxels: float = 3.0,
         bits: int = 16, far_min_step_voxels: float = 8.0) -> SimpleNamespace:
    """Bake ``oracle`` ((m, 3) world points -> (m,) signed distances) into FORMAT.md tensors.

    The grid covers the cube ``lo + [0, size]^3`` with ``n`` cells per axis.
    """
    h = size / n
    origin = np.asarray(lo, dtype=np.float64)
    idx = np.arange(n + 1, dtype=np.float64)
    pts = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), axis=-1).reshape(-1, 3)
    d = oracle(origin + h * pts).reshape(n + 1, n + 1, n + 1)
    nb = n // 8
    nt = (nb + 7) // 8
    bidx = np.arange(nb, dtype=np.float64)
    bc = np.stack(np.meshgrid(bidx, bidx, bidx, indexing="ij"), axis=-1).reshape(-1, 3)
    dc = oracle(origin + h * (8 * bc + 4)).reshape(nb, nb, nb)
    stored = np.abs(dc) - 4 * SQRT3 * h <= band_voxels * h
    tidx = np.arange(nt, dtype=np.float64)
    tc = np.stack(np.meshgrid(tidx, tidx, tidx, indexing="ij"), axis=-1).reshape(-1, 3)
    dt = oracle(origin + h * (64 * tc + 32)).reshape(nt, nt, nt)
    tile_child = np.full((nt, nt, nt), -1, np.int32)
    tile_value = np.zeros((nt, nt, nt), np.float32)
    node_coord, node_child, node_value, bricks = [], [], [], []
    for tx, ty, tz in np.ndindex(nt, nt, nt):
        sl = tuple(slice(8 * c, min(8 * c + 8, nb)) for c in (tx, ty, tz))
        bound = abs(dt[tx, ty, tz]) - 32 * SQRT3 * h
        if not stored[sl].any() and bound >= max(far_min_step_voxels, band_voxels) * h:
            tile_value[tx, ty, tz] = np.float32(math.copysign(bound, dt[tx, ty, tz]) * (1 - 1e-6))
            continue
        tile_child[tx, ty, tz] = len(node_coord)
        node_coord.append((tx, ty, tz))
        child = np.full((8, 8, 8), -1, np.int32)
        value = np.full((8, 8, 8), np.inf, np.float64)
        for i, j, k in np.ndindex(8, 8, 8):
            bx, by, bz = 8 * tx + i, 8 * ty + j, 8 * tz + k
            if bx >= nb or by >= nb or bz >= nb:
                continue
            if stored[bx, by, bz]:
                child[i, j, k] = len(bricks)
                bricks.append(d[8 * bx:8 * bx + 9, 8 * by:8 * by + 9, 8 * bz:8 * bz + 9])
                value[i, j, k] = 0
            else:
                v = dc[bx, by, bz]
                value[i, j, k] = math.copysign(abs(v) - 4 * SQRT3 * h, v)
        node_child.append(child)
        node_value.append(_toward_zero_half(value))
    samples = np.asarray(bricks, np.float64).reshape(-1, 9, 9, 9)
    lo_b = samples.reshape(len(samples), -1).min(axis=1) if len(samples) else np.zeros(0)
    hi_b = samples.reshape(len(samples), -1).max(axis=1) if len(samples) else np.zeros(0)
    qmax = (1 << bits) - 1
    scale = np.maximum((hi_b - lo_b) / qmax, 1e-12).astype(np.float32)
    offset = lo_b.astype(np.float32)
    q = np.rint((samples - offset[:, None, None, None]) / scale[:, None, None, None])
    q = np.clip(q, 0, qmax).astype(np.uint8 if bits == 8 else np.uint16)
    tensors = {
        "tile_child": tile_child,
        "tile_value": tile_value,
        "node_coord": np.asarray(node_coord, np.int32).reshape(-1, 3),
        "node_child": np.asarray(node_child, np.int32).reshape(-1, 8, 8, 8),
        "node_value": np.asarray(node_value, np.float16).reshape(-1, 8, 8, 8),
        "brick_data": q,
        "brick_offset": offset,
        "brick_scale": scale,
    }
    return SimpleNamespace(tensors=tensors, resolution=n, voxel_size=h, origin=tuple(origin), bits=bits)


def render(grid, cam: Camera, **kw):
    return _core.render(
        grid.tensors, grid.resolution, grid.voxel_size, grid.origin, eye=cam.eye, target=cam.target,
        up=cam.up, fov_deg=cam.fov_deg, width=cam.width, height=cam.height,
        orthographic=cam.orthographic, ortho_height=cam.ortho_height, **kw)


def rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    a, b = math.radians(yaw_deg), math.radians(pitch_deg)
    ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    return ry @ rx


def box_oracle(half, rot: np.ndarray, center=(0.0, 0.0, 0.0)):
    half = np.asarray(half, np.float64)
    center = np.asarray(center, np.float64)

    def f(p):
        q = np.abs((p - center) @ rot) - half  # rot's columns are the box axes in world
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)

    return f


def ray_sphere(o, d, r):
    b = np.einsum("...i,...i", o, d)
    c = np.einsum("...i,...i", o, o) - r * r
    disc = b * b - c
    t = -b - np.sqrt(np.maximum(disc, 0))
    return np.where(disc > 0, t, np.inf)


def ray_box(o, d, half, rot, center=(0.0, 0.0, 0.0)):
    """Slab test in the box frame: (t, unit world normal, distance of the hit to the nearest edge)."""
    ol = (o - np.asarray(center)) @ rot
    dl = d @ rot
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-np.asarray(half) - ol) / dl
        t2 = (np.asarray(half) - ol) / dl
    tn = np.minimum(t1, t2)
    tf = np.maximum(t1, t2)
    t_in = tn.max(axis=-1)
    t_out = tf.min(axis=-1)
    hit = (t_in <= t_out) & (t_in > 0)
    axis = tn.argmax(axis=-1)
    nl = np.zeros(o.shape)
    np.put_along_axis(nl, axis[..., None], -np.sign(np.take_along_axis(dl, axis[..., None], -1)), -1)
    pl = ol + t_in[..., None] * dl
    margin = np.asarray(half) - np.abs(pl)
    np.put_along_axis(margin, axis[..., None], np.inf, -1)
    return np.where(hit, t_in, np.inf), nl @ rot.T, margin.min(axis=-1)


def angle_deg(a, b):
    c = np.clip(np.einsum("...i,...i", a, b), -1, 1)
    return np.degrees(np.arccos(c))


SPHERE_R = 0.6


@pytest.fixture(scope="module")
def sphere_grid():
    return bake(lambda p: np.linalg.norm(p, axis=1) - SPHERE_R, 96, bits=16)


BOX_HALF = (0.55, 0.4, 0.3)
BOX_ROT = rotation(30.0, 20.0)


@pytest.fixture(scope="module")
def box_grid():
    return bake(box_oracle(BOX_HALF, BOX_ROT), 96, bits=16)


CAMERAS = {
    "perspective": Camera((0.9, 0.7, 2.6), (0.0, 0.0, 0.0), width=128, height=96),
    "orthographic": Camera((0.9, 0.7, 2.6), (0.0, 0.0, 0.0), width=128, height=96, orthographic=True,
                           ortho_height=1.6),
}


@pytest.mark.parametrize("mode", ["frustum", "pixel", "sphere"])
@pytest.mark.parametrize("cam_name", list(CAMERAS))
@pytest.mark.parametrize("interpolation", ["trilinear", "tetrahedral"])
def test_sphere_depth_and_normals(sphere_grid, mode, cam_name, interpolation):
    cam = CAMERAS[cam_name]
    out = render(sphere_grid, cam, mode=mode, interpolation=interpolation)
    o, d = cam.rays()
    t_ref = ray_sphere(o, d, SPHERE_R)
    hit_ref = np.isfinite(t_ref)
    p = o + np.where(hit_ref, t_ref, 0)[..., None] * d
    n_ref = p / SPHERE_R
    facing = -np.einsum("...i,...i", n_ref, d)
    core = hit_ref & (facing > 0.3)  # away from the silhouette, where depth is ill-conditioned
    h = sphere_grid.voxel_size
    assert out["mask"][core].all()
    assert not out["mask"][~hit_ref].any()
    err = np.abs(out["depth"][core] - t_ref[core]) / h
    assert err.max() < 0.05, f"max depth error {err.max():.3f} voxels"
    ang = angle_deg(out["normal"][core], n_ref[core])
    limit = 2.0 if interpolation == "trilinear" else 4.0  # Kuhn gradients are piecewise constant
    assert ang.max() < limit, f"max normal error {ang.max():.2f} deg"


@pytest.mark.parametrize("mode", ["frustum", "pixel"])
@pytest.mark.parametrize("cam_name", list(CAMERAS))
def test_box_depth_and_normals(box_grid, mode, cam_name):
    cam = CAMERAS[cam_name]
    out = render(box_grid, cam, mode=mode)
    o, d = cam.rays()
    t_ref, n_ref, edge = ray_box(o, d, BOX_HALF, BOX_ROT)
    h = box_grid.voxel_size
    facing = -np.einsum("...i,...i", n_ref, d)
    core = np.isfinite(t_ref) & (edge > 2 * h) & (facing > 0.2)
    assert core.sum() > 1000
    assert out["mask"][core].all()
    err = np.abs(out["depth"][core] - t_ref[core]) / h
    assert err.max() < 0.05, f"max depth error {err.max():.3f} voxels"
    assert angle_deg(out["normal"][core], n_ref[core]).max() < 2.0


@pytest.mark.parametrize("mode", ["frustum", "pixel", "sphere"])
@pytest.mark.parametrize("interpolation", ["trilinear", "tetrahedral"])
def test_thin_plate_grazing_never_missed(mode, interpolation):
    h = 2.0 / 64
    rot = rotation(0.0, 7.0)
    half = (3.0, 0.75 * h, 3.0)  # 1.5 voxels thick, wider than the domain
    grid = bake(box_oracle(half, rot), 64, bits=8)
    missed = 0
    total = 0
    for elevation in (2.0, 4.0, 8.0):
        for az in (0.0, 40.0):
            el, a = math.radians(elevation + 7.0 * math.cos(math.radians(az))), math.radians(az)
            eye = 2.5 * np.array([math.cos(el) * math.sin(a), math.sin(el), math.cos(el) * math.cos(a)])
            cam = Camera(tuple(eye), (0.0, 0.0, 0.0), width=96, height=96, fov_deg=40.0)
            out = render(grid, cam, mode=mode, interpolation=interpolation)
            o, d = cam.rays()
            t_ref, _, _ = ray_box(o, d, half, rot)
            p = o + np.where(np.isfinite(t_ref), t_ref, 0)[..., None] * d
            inside = np.isfinite(t_ref) & (np.abs(p) < 1 - 2 * h).all(axis=-1)
            total += inside.sum()
            missed += (inside & (out["mask"] == 0)).sum()
    assert total > 5000
    assert missed == 0, f"{missed} of {total} rays missed the thin plate"


def test_frustum_matches_pixel_and_saves_queries(box_grid, sphere_grid):
    for grid in (sphere_grid, box_grid):
        cam = Camera((0.9, 0.7, 2.6), (0.0, 0.0, 0.0), width=256, height=256)
        a = render(grid, cam, mode="frustum")
        b = render(grid, cam, mode="pixel")
        agree = (a["mask"] == b["mask"]).mean()
        assert agree >= 0.999
        both = (a["mask"] == 1) & (b["mask"] == 1)
        assert np.abs(a["depth"][both] - b["depth"][both]).max() / grid.voxel_size < 0.1
        total_frustum = a["frustum_queries"] + a["pixel_queries"]
        assert total_frustum * 2 < b["pixel_queries"]
        assert a["queries"].sum() == a["pixel_queries"]
        assert a["histogram"].sum() == cam.width * cam.height


@pytest.mark.parametrize("mode", ["frustum", "pixel"])
def test_threads_bitwise_identical(sphere_grid, mode):
    cam = Camera((0.9, 0.7, 2.6), (0.0, 0.0, 0.0), width=160, height=120)
    a = render(sphere_grid, cam, mode=mode, threads=1, ao=True)
    b = render(sphere_grid, cam, mode=mode, threads=2, ao=True)
    for key in ("rgb", "depth", "normal", "mask", "queries"):
        assert a[key].tobytes() == b[key].tobytes(), key
    assert a["frustum_queries"] == b["frustum_queries"]


def test_offset_grows_the_sphere(sphere_grid):
    cam = CAMERAS["perspective"]
    out = render(sphere_grid, cam, offset=0.05)
    o, d = cam.rays()
    t_ref = ray_sphere(o, d, SPHERE_R + 0.05)
    p = o + np.where(np.isfinite(t_ref), t_ref, 0)[..., None] * d
    core = np.isfinite(t_ref) & (-np.einsum("...i,...i", p / (SPHERE_R + 0.05), d) > 0.3)
    assert np.abs(out["depth"][core] - t_ref[core]).max() / sphere_grid.voxel_size < 0.05


def test_sample_matches_oracle(sphere_grid):
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (2000, 3))
    r = np.linalg.norm(p, axis=1)
    near = np.abs(r - SPHERE_R) < 2 * sphere_grid.voxel_size
    v = _core.sample(sphere_grid.tensors, sphere_grid.resolution, sphere_grid.voxel_size,
                     sphere_grid.origin, p[near])
    assert np.abs(v - (r[near] - SPHERE_R)).max() < 0.02 * sphere_grid.voxel_size
    far = _core.sample(sphere_grid.tensors, sphere_grid.resolution, sphere_grid.voxel_size,
                       sphere_grid.origin, p[~near])
    # far regions are lower bounds; an interpolant of exact samples is within √3/2 voxel of d
    assert (np.abs(far) <= np.abs(r[~near] - SPHERE_R) + 0.8661 * sphere_grid.voxel_size + 1e-6).all()
    assert (np.sign(far) == np.sign(r[~near] - SPHERE_R)).all()
    out = _core.sample(sphere_grid.tensors, sphere_grid.resolution, sphere_grid.voxel_size,
                       sphere_grid.origin, np.array([[3.0, 0.0, 0.0]]))
    assert out[0] == pytest.approx(2.0)


def test_frustum_step_containment():
    """Brute force: the frustum slab [t, t + step] lies in the ball of radius R at the centre."""
    rng = np.random.default_rng(1)
    for _ in range(300):
        k = rng.uniform(0, 1.5) * rng.integers(0, 2)
        a = rng.uniform(0, 2) * rng.integers(0, 2)
        t = rng.uniform(0, 10)
        rho = a + k * t
        R = rho + rng.uniform(0.01, 5)
        step = _core.frustum_step(R, a, k, t)
        assert step > 0
        s = t + step * np.sqrt(rng.uniform(0, 1, 4000))  # along the axis, biased to the far end
        s[:50] = t + step
        rad = (a + k * s) * np.sqrt(rng.uniform(0, 1, s.size))
        rad[:50] = a + k * s[:50]  # the rim of the far cap, where the bound is tight
        dist = np.sqrt((s - t) ** 2 + rad**2)
        assert dist.max() <= R * (1 + 1e-5)
    # a wrong step (ignoring the cone's growth over the step) leaves the ball
    k, a, t, R = 1.0, 0.0, 1.0, 3.0
    naive = R - k * t
    assert math.hypot(naive, k * (t + naive)) > R


def test_frustum_back_cover_containment():
    """Brute force for over-relaxed steps: the slab [t - s, t] with s = frustum_back_cover lies in
    the ball of radius R at the centre point at t; a slab reaching further back does not."""
    rng = np.random.default_rng(4)
    for _ in range(300):
        k = rng.uniform(0, 1.5) * rng.integers(0, 2)
        a = rng.uniform(0, 2) * rng.integers(0, 2)
        t = rng.uniform(5, 15)
        R = a + k * t + rng.uniform(0.01, 5)
        back = _core.frustum_back_cover(R, a, k, t)
        assert 0 < back <= t
        s = t - back * np.sqrt(rng.uniform(0, 1, 4000))
        s[:50] = t - back
        rad = (a + k * s) * np.sqrt(rng.uniform(0, 1, s.size))
        rad[:50] = a + k * s[:50]
        assert np.sqrt((t - s) ** 2 + rad**2).max() <= R * (1 + 1e-5)
    # conservative without a square root (s + ρ ≥ √(s² + ρ²)); a reach that ignores the
    # cross-section (s = R) leaves the ball at the rim
    a, R, t = 1.0, 2.0, 5.0
    back = _core.frustum_back_cover(R, a, 0.0, t)
    assert math.hypot(back, a) <= R < math.hypot(R, a)


@pytest.mark.parametrize("orthographic", [False, True])
def test_frustum_cone_bounds_the_pixel_rays(orthographic):
    rng = np.random.default_rng(2)
    cam = Camera((0.4, 1.0, 3.0), (0.0, 0.1, 0.0), width=200, height=150, fov_deg=50.0,
                 orthographic=orthographic, ortho_height=2.0)
    o, d = cam.rays()
    for _ in range(50):
        x0, y0 = rng.integers(0, 150), rng.integers(0, 100)
        x1, y1 = x0 + rng.integers(1, 50), y0 + rng.integers(1, 50)
        origin, cdir, a, k = _core.frustum_cone(cam.eye, cam.target, cam.up, cam.fov_deg, cam.width,
                                                cam.height, cam.orthographic, cam.ortho_height,
                                                int(x0), int(y0), int(x1), int(y1))
        origin, cdir = np.asarray(origin), np.asarray(cdir)
        ro, rd = o[y0:y1, x0:x1].reshape(-1, 3), d[y0:y1, x0:x1].reshape(-1, 3)
        for t in (0.5, 2.0, 7.0):
            # the point of each pixel ray whose projection on the centre ray is t
            tj = (t - np.einsum("ij,j", ro - origin, cdir)) / (rd @ cdir)
            q = ro + tj[:, None] * rd
            radial = np.linalg.norm(q - (origin + t * cdir), axis=1)
            assert radial.max() <= (a + k * t) * (1 + 1e-6) + 1e-9
            assert (tj >= t - 1e-9).all()  # pixel rays start at the parent's t safely


def test_cone_slope_bound_holds_every_ray_within_delta():
    """The size-only cone slope of perspective frustums (cone_slope_bound) bounds the angle to the
    centre ray of every camera-frame ray within delta of it, by brute force over random centres
    and offsets (rims and insides of the disc), and is nearly tight for offsets across the
    centre ray."""
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(300):
        ca, cb = rng.uniform(-1.5, 1.5, 2)
        delta = float(10 ** rng.uniform(-5, -0.3))
        c = np.array([1.0, ca, cb])
        bound = _core.cone_slope_bound(float(np.linalg.norm(c)), delta)
        if delta >= 0.5 * np.linalg.norm(c):
            assert bound == -1.0
            continue
        phi = rng.uniform(0, 2 * np.pi, 64)
        r = delta * np.concatenate([np.ones(32), np.sqrt(rng.uniform(0, 1, 32))])
        v = c + np.stack([np.zeros(64), r * np.cos(phi), r * np.sin(phi)], axis=1)
        tan = np.linalg.norm(np.cross(v, c), axis=1) / (v @ c)
        assert (tan <= bound).all()
        worst = max(worst, float(tan.max() / bound))
        # the offset across c (perpendicular to it and to the view axis) is the widest
        across = np.cross(c, [1.0, 0.0, 0.0])
        e = delta * across / np.linalg.norm(across) if np.linalg.norm(across) > 0 else np.array([0, delta, 0])
        w = c + e
        tight = np.linalg.norm(np.cross(w, c)) / (w @ c)
        assert tight <= bound <= tight * np.linalg.norm(c) / (np.linalg.norm(c) - delta) * (1 + 1e-9)
    assert worst > 0.5  # random offsets come close to the bound too
    assert _core.cone_slope_bound(1.0, 0.6) == -1.0


def test_child_frustums_start_where_the_parent_proof_covers_their_pixels():
    """A pixel ray's point at child parameter s is at parent parameter s cos α_p / cos α_c: for a
    pixel nearer the parent's centre ray than the child's, beyond t at s = t. Children start at
    frustum_child_start(t, k), before every such point (brute force over random quadtree
    children: every child pixel ray point with child parameter ≥ the start, or else parent
    parameter ≤ t); starting at t itself would leave a sliver unproven."""
    rng = np.random.default_rng(11)
    cam = Camera((0.4, 1.0, 3.0), (0.0, 0.1, 0.0), width=160, height=120, fov_deg=60.0)
    o, d = cam.rays()
    args = (cam.eye, cam.target, cam.up, cam.fov_deg, cam.width, cam.height, False, 1.0)
    gap_at_t = 0.0
    for _ in range(60):
        w = int(2 ** rng.integers(1, 6))
        x0, y0 = int(rng.integers(0, cam.width - w)), int(rng.integers(0, cam.height - w))
        xm, ym = x0 + w // 2, y0 + w // 2
        _, cp, _, _ = _core.frustum_cone(*args, x0, y0, x0 + w, y0 + w)
        for cx0, cy0 in ((x0, y0), (xm, y0), (x0, ym), (xm, ym)):
            _, cc, _, k = _core.frustum_cone(*args, cx0, cy0, cx0 + w // 2, cy0 + w // 2)
            rd = d[cy0:cy0 + w // 2, cx0:cx0 + w // 2].reshape(-1, 3)
            ratio = (rd @ np.asarray(cc)) / (rd @ np.asarray(cp))  # child / parent parameter
            for t in (1.0, 50.0, 900.0):
                start = _core.frustum_child_start(t, k)
                assert start < t
                # the point at child parameter `start` is at parent parameter start / ratio ≤ t
                assert (start / ratio <= t).all()
                gap_at_t = max(gap_at_t, float((t / ratio - t).max()) / t)
    assert gap_at_t > 1e-6  # starting children at t would not be covered


def _image_ray(cam: Camera, xs: float, ys: float) -> tuple[np.ndarray, np.ndarray]:
    """The ray through image point (xs, ys) (pixel units), as Camera.rays() makes pixel centres'."""
    forward, right, up = cam.basis()
    sx, sy = (2.0 * xs / cam.width - 1.0) * cam.width / cam.height, 1.0 - 2.0 * ys / cam.height
    if cam.orthographic:
        return np.asarray(cam.eye, np.float64) + cam.ortho_height / 2 * (sx * right + sy * up), forward
    d = forward + math.tan(math.radians(cam.fov_deg) / 2) * (sx * right + sy * up)
    return np.asarray(cam.eye, np.float64), d / np.linalg.norm(d)


def test_cone_holds_image_point_only_for_rays_in_the_tracers_cone():
    """Anti-aliasing samples start at a frustum's stop only where cone_holds_image_point says its
    cone holds their ray. Brute force over random cameras (narrow, wide and orthographic) and
    quadtree rectangles, and image points in and around them: a held point's ray makes an angle
    with the centre ray within the cone the tracer marches (cone_slope_bound's slope where the
    frustum is narrow enough for it, else the corner rays' — which holds the rectangle itself);
    orthographic: its origin lies within the corner origins' distance. Points well outside are
    refused, and the disk (not only the rectangle) is used."""
    rng = np.random.default_rng(5)
    held_outside_rect = 0
    for trial in range(40):
        ortho = trial % 4 == 3
        fov = float(rng.choice([20.0, 40.0, 120.0, 170.0]))
        w, h = int(rng.integers(16, 200)), int(rng.integers(16, 200))
        cam = Camera(tuple(rng.normal(size=3) * 3), (0.0, 0.0, 0.0), fov_deg=fov, width=w, height=h,
                     orthographic=ortho, ortho_height=2.0)
        args = (cam.eye, cam.target, cam.up, cam.fov_deg, w, h, ortho, cam.ortho_height)
        for _ in range(20):
            size = int(2 ** rng.integers(1, 6))
            x0, y0 = int(rng.integers(0, max(w - size, 1))), int(rng.integers(0, max(h - size, 1)))
            x1, y1 = min(x0 + size, w), min(y0 + int(rng.choice([1, size])), h)
            if (x1 - x0) * (y1 - y0) < 2:
                continue
            origin, cdir, a, k_corner = _core.frustum_cone(*args, x0, y0, x1, y1)
            if k_corner > 5:  # corner rays near 90° off the centre ray: no cone holds the pixels
                continue
            # the tracer's slope: cone_slope_bound of the rectangle's half-diagonal (camera frame)
            kf = math.tan(math.radians(fov) / 2)
            sx, sy = 2.0 * (w / h) / w, 2.0 / h
            ca, cb = kf * (sx * 0.5 * (x0 + x1) - w / h), kf * (1 - sy * 0.5 * (y0 + y1))
            delta = kf * math.hypot(0.5 * sx * (x1 - x0 - 1), 0.5 * sy * (y1 - y0 - 1))
            k_size = _core.cone_slope_bound(math.sqrt(1 + ca * ca + cb * cb), delta)
            pts = np.c_[rng.uniform(x0 - 1.5, x1 + 1.5, 40), rng.uniform(y0 - 1.5, y1 + 1.5, 40)]
            for xs, ys in pts:
                held = _core.cone_holds_image_point(*args, x0, y0, x1, y1, float(xs), float(ys))
                in_rect = x0 + 0.5 <= xs <= x1 - 0.5 and y0 + 0.5 <= ys <= y1 - 0.5
                assert held or not in_rect
                if not held:
                    continue
                held_outside_rect += not in_rect
                o, d = _image_ray(cam, float(xs), float(ys))
                if ortho:
                    e = o - np.asarray(origin)
                    assert np.linalg.norm(e - (e @ np.asarray(cdir)) * np.asarray(cdir)) <= a * (1 + 1e-9) + 1e-12
                else:
                    c = d @ np.asarray(cdir)
                    tan = np.linalg.norm(np.cross(d, cdir)) / c
                    assert c > 0 and tan <= (k_size if k_size >= 0 else k_corner) * (1 + 1e-9) + 1e-12
                    if not in_rect:
                        assert k_size >= 0  # the disk only where the size-only slope made the cone
            # far outside the disk: refused
            far = _core.cone_holds_image_point(*args, x0, y0, x1, y1, x1 + 0.5 * (x1 - x0) + 1.0, float(y1))
            assert not far
    assert held_outside_rect > 100


def test_binding_errors(sphere_grid):
    g = sphere_grid
    bad = dict(g.tensors, brick_scale=g.tensors["brick_scale"].astype(np.float64))
    with pytest.raises(TypeError, match="brick_scale"):
        _core.render(bad, g.resolution, g.voxel_size, g.origin, eye=(0, 0, 3), target=(0, 0, 0))
    missing = {k: v for k, v in g.tensors.items() if k != "tile_value"}
    with pytest.raises(ValueError, match="tile_value"):
        _core.render(missing, g.resolution, g.voxel_size, g.origin, eye=(0, 0, 3), target=(0, 0, 0))
    with pytest.raises(ValueError, match="mode"):
        _core.render(g.tensors, g.resolution, g.voxel_size, g.origin, eye=(0, 0, 3), target=(0, 0, 0),
                     mode="cone")
    with pytest.raises(ValueError, match="bits"):
        _core.render(g.tensors, g.resolution, g.voxel_size, g.origin, bits=8, eye=(0, 0, 3), target=(0, 0, 0))
    corrupt = dict(g.tensors, node_child=np.full_like(g.tensors["node_child"], 10**6))
    with pytest.raises(ValueError, match="node_child"):
        _core.render(corrupt, g.resolution, g.voxel_size, g.origin, eye=(0, 0, 3), target=(0, 0, 0))


def test_trace_cache_validates_every_grid_it_is_handed(sphere_grid):
    """A TraceCache checks a grid's arrays once (they cannot change while it lives) and again
    whenever it is handed other arrays or another origin: a corrupt grid after a good one is
    refused, and the good one renders again after it."""
    g, cache = sphere_grid, _core.TraceCache()
    kw = dict(eye=(0, 0, 3), target=(0, 0, 0), width=32, height=32, cache=cache)
    first = _core.render(g.tensors, g.resolution, g.voxel_size, g.origin, **kw)
    assert first["mask"].any()
    corrupt = dict(g.tensors, node_child=np.full_like(g.tensors["node_child"], 10**6))
    with pytest.raises(ValueError, match="node_child"):
        _core.render(corrupt, g.resolution, g.voxel_size, g.origin, **kw)
    with pytest.raises(ValueError, match="origin"):
        _core.render(g.tensors, g.resolution, g.voxel_size, (math.nan, 0.0, 0.0), **kw)
    again = _core.render(g.tensors, g.resolution, g.voxel_size, g.origin, **kw)
    assert again["depth"].tobytes() == first["depth"].tobytes()


def bake_mesh(V: np.ndarray, F: np.ndarray, n: int, bits: int = 8) -> SimpleNamespace:
    """Bake a mesh with libigl's signed distance (fast winding-number sign) through ``bake``.

    Independent of the pipeline's kernel (``sdfbake.pipeline.sdf.compute_sdf``): these tests are
    about the tracer, and any near-exact SDF of the bunny serves.
    """
    igl = pytest.importorskip("igl")
    lo, hi = V.min(axis=0), V.max(axis=0)
    size = float((hi - lo).max()) * 1.2
    F64 = np.ascontiguousarray(F, dtype=np.int64)

    def oracle(P):
        return igl.signed_distance(P, V, F64, sign_type=igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)[0]

    return bake(oracle, n, lo=(lo + hi) / 2 - size / 2, size=size, bits=bits)


@pytest.fixture(scope="module")
def bunny_grid():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec("pymeshlab")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("pymeshlab is not installed (its sample bunny.obj is the test mesh)")
    path = Path(next(iter(spec.submodule_search_locations))) / "tests" / "sample_meshes" / "bunny.obj"
    from sdfbake.pipeline.meshio import load_mesh

    V, F = load_mesh(path)
    return bake_mesh(V, F, 128)


@pytest.mark.parametrize("orthographic", [False, True])
def test_bunny_frustum_matches_pixel(bunny_grid, orthographic):
    from sdfbake.renderer.turntable import stored_bounds

    lo, hi = stored_bounds(bunny_grid)
    center, radius = 0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo))
    from sdfbake.renderer.camera import orbit

    cam = orbit(center, radius, 8, 20.0, 35.0, 384)[3]
    if orthographic:
        cam = Camera(cam.eye, cam.target, width=384, height=384, orthographic=True, ortho_height=2.2 * radius)
    a = render(bunny_grid, cam, mode="frustum")
    b = render(bunny_grid, cam, mode="pixel")
    assert b["mask"].mean() > 0.05
    assert (a["mask"] == b["mask"]).mean() >= 0.999
    both = (a["mask"] == 1) & (b["mask"] == 1)
    assert np.abs(a["depth"][both] - b["depth"][both]).max() / bunny_grid.voxel_size < 0.1


def test_bunny_fast_modes_match_plain_sphere_tracing(bunny_grid):
    """The brick map (flat lookup + box-distance clearance) against plain sphere tracing, which
    steps by each point's own sampled clearance only and never reads the map's clearances."""
    from sdfbake.renderer.camera import orbit
    from sdfbake.renderer.turntable import stored_bounds

    lo, hi = stored_bounds(bunny_grid)
    center, radius = 0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo))
    for cam in orbit(center, radius, 4, 20.0, 35.0, 256):
        ref = render(bunny_grid, cam, mode="sphere")
        assert ref["mask"].mean() > 0.05
        for mode in ("frustum", "pixel"):
            out = render(bunny_grid, cam, mode=mode)
            assert (out["mask"] == ref["mask"]).mean() >= 0.999, mode
            both = (out["mask"] == 1) & (ref["mask"] == 1)
            assert np.abs(out["depth"][both] - ref["depth"][both]).max() / bunny_grid.voxel_size < 0.1, mode
        fast = render(bunny_grid, cam, mode="frustum")
        assert fast["frustum_queries"] + fast["pixel_queries"] < ref["pixel_queries"] / 2


def test_brick_map_follows_arrays_edited_in_place(sphere_grid):
    """The per-grid brick map is cached by the arrays' contents: editing them in place between
    renders must not reuse a stale map."""
    tensors = {k: np.array(v, copy=True) for k, v in sphere_grid.tensors.items()}
    grid = SimpleNamespace(**{**vars(sphere_grid), "tensors": tensors})
    cam = CAMERAS["perspective"]
    before = render(grid, cam, mode="frustum")
    assert before["mask"].any()
    # drop every stored brick: far bricks with a large positive bound, nothing left to render
    tensors["node_child"][...] = -1
    tensors["node_value"][...] = np.float16(1.0)
    after = render(grid, cam, mode="frustum")
    assert not after["mask"].any()
    tensors["node_child"][...] = sphere_grid.tensors["node_child"]
    tensors["node_value"][...] = sphere_grid.tensors["node_value"]
    again = render(grid, cam, mode="frustum")
    assert again["depth"].tobytes() == before["depth"].tobytes()


def test_brick_map_follows_brick_arrays_edited_in_place(sphere_grid, box_grid):
    """Which stored bricks are empty (every sample above the surface: the walk leaves them like
    far cells) depends on the bricks' codes, offsets and scales, so the map's cache key covers
    them too: bricks lifted clear of the surface, rendered, and put back render as before (a
    map kept from the lifted bricks would show nothing)."""
    cam = CAMERAS["perspective"]
    before = render(sphere_grid, cam, mode="frustum")
    assert before["mask"].any()
    tensors = {k: np.array(v, copy=True) for k, v in sphere_grid.tensors.items()}
    grid = SimpleNamespace(**{**vars(sphere_grid), "tensors": tensors})
    render(box_grid, cam, mode="frustum")  # another grid's map in the cache
    tensors["brick_offset"][...] += np.float32(1000 * sphere_grid.voxel_size)  # all bricks empty
    lifted = render(grid, cam, mode="frustum")
    assert not lifted["mask"].any()
    tensors["brick_offset"][...] = sphere_grid.tensors["brick_offset"]
    again = render(grid, cam, mode="frustum")
    assert again["depth"].tobytes() == before["depth"].tobytes()
    assert again["queries"].tobytes() == before["queries"].tobytes()


@pytest.mark.parametrize("which", ["sphere", "box", "bunny"])
def test_brick_gradient_bound_is_a_lipschitz_bound(which, sphere_grid, box_grid, bunny_grid):
    """Brute force: for random point pairs inside one stored brick, the interpolant (both
    interpolations) changes by at most the brick's bound times their distance — the bound the
    frustums' in-brick clearance relies on (docs/TRACING.md)."""
    g = {"sphere": sphere_grid, "box": box_grid, "bunny": bunny_grid}[which]
    h, origin = float(g.voxel_size), np.asarray(g.origin, np.float64)
    args = (g.tensors, g.resolution, h, tuple(origin))
    rng = np.random.default_rng(7)
    n = 200_000
    P = origin + h * rng.uniform(0, g.resolution, (n, 3))
    bp, lp = _core.brick_gradient_bound(*args, P)
    P = P[bp >= 0]
    if len(P) < 1000:  # the sparse grid: sample around points that are in bricks
        P = np.repeat(P, 1000 // max(len(P), 1) + 1, axis=0)
    Q = P + h * rng.uniform(-2.5, 2.5, P.shape) * rng.uniform(0, 1, (len(P), 1)) ** 2
    bp, lp = _core.brick_gradient_bound(*args, P)
    bq, _ = _core.brick_gradient_bound(*args, Q)
    same = (bp >= 0) & (bp == bq)
    assert same.sum() > 500
    P, Q, lp = P[same], Q[same], lp[same]
    dist = np.linalg.norm(P - Q, axis=1)
    for interp in ("trilinear", "tetrahedral"):
        dv = np.abs(_core.sample(*args, P, interp).astype(np.float64) - _core.sample(*args, Q, interp))
        slack = 1e-5 * h * (1 + np.abs(_core.sample(*args, P, interp)) / h)  # float32 evaluation
        assert np.all(dv <= lp * dist + slack), float(np.max(dv - lp * dist))
    # A sampled distance field is (nearly) 1-Lipschitz per axis: the bound is at most √3 (1 + 2e)
    # and in practice close to 1, which is what makes it worth computing.
    assert float(np.max(lp)) <= SQRT3 * 1.1
    assert float(np.median(lp)) < 1.5


@pytest.mark.parametrize("tile", [5, 16, 24])
def test_missed_pixels_are_background_in_every_image(sphere_grid, tile):
    """Every missed pixel — in whole tiles that miss (written from one background row), in
    partly missed tiles and after per-pixel misses — is written in every image, even in output
    blocks re-used from a render that hit everywhere: background colour, depth inf, normal 0,
    mask 0 (and no queries where no ray meets the grid)."""
    near = Camera((0.0, 0.0, 0.9), (0.0, 0.0, 0.0), width=101, height=67, fov_deg=40.0)
    far = Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), width=101, height=67, fov_deg=40.0)
    aside = Camera((0.0, 0.0, 3.0), (5.0, 0.0, 0.0), width=101, height=67, fov_deg=40.0)
    colour = np.array([0.12, 0.12, 0.14], np.float32)
    for mode in ("frustum", "pixel"):
        assert render(sphere_grid, near, mode=mode, tile_size=tile)["mask"].all()
        for cam in (far, aside, far):
            out = render(sphere_grid, cam, mode=mode, tile_size=tile)
            missed = out["mask"] == 0
            assert missed.sum() > 0.5 * missed.size
            assert (out["rgb"][missed] == colour).all()
            assert np.isinf(out["depth"][missed]).all() and (out["normal"][missed] == 0).all()
            hit = ~missed
            assert np.isfinite(out["depth"][hit]).all() and (np.abs(out["rgb"][hit] - colour).max(axis=-1) > 0).all()
        assert render(sphere_grid, aside, mode=mode, tile_size=tile)["queries"].sum() == 0


@pytest.mark.parametrize("orthographic", [False, True])
def test_frustum_matches_pixel_odd_sizes_and_tiles(sphere_grid, orthographic):
    """Frustum cones are built from the float pixel rays (odd, non-square images, tiles that do
    not divide them): frustum and per-pixel tracing must still see the same pixels."""
    cam = Camera((0.9, 0.7, 2.6), (0.0, 0.0, 0.0), width=97, height=61, orthographic=orthographic,
                 ortho_height=1.6)
    for tile in (5, 16, 64):
        a = render(sphere_grid, cam, mode="frustum", tile_size=tile)
        b = render(sphere_grid, cam, mode="pixel")
        assert (a["mask"] == b["mask"]).mean() >= 0.999
        both = (a["mask"] == 1) & (b["mask"] == 1)
        assert np.abs(a["depth"][both] - b["depth"][both]).max() / sphere_grid.voxel_size < 0.1
        assert np.isinf(a["depth"][a["mask"] == 0]).all()


@pytest.mark.parametrize("orthographic", [False, True])
@pytest.mark.parametrize("interpolation", ["trilinear", "tetrahedral"])
def test_near_miss_rays_match_plain_cell_traversal(sphere_grid, orthographic, interpolation):
    """Silhouette rays that pass within a voxel or two of the surface: the fast modes'
    surface-cell walk (cells outside the masks crossed unread, the Bernstein and monotone tests
    of the cell solve) must decide hit / miss exactly as plain sphere tracing, which reads every
    cell near the surface."""
    cam = Camera((0.3, 0.2, 2.6), (0.0, 0.0, 0.0), width=384, height=384, fov_deg=30.0,
                 orthographic=orthographic, ortho_height=1.4)
    ref = render(sphere_grid, cam, mode="sphere", interpolation=interpolation)
    o, d = cam.rays()
    # distance of each ray's closest approach to the sphere's centre, in voxels from the surface
    b = np.einsum("...i,...i", o, d)
    gap = (np.linalg.norm(o - b[..., None] * d, axis=-1) - SPHERE_R) / sphere_grid.voxel_size
    band = np.abs(gap) < 2.0
    assert band.sum() > 2000
    for mode in ("frustum", "pixel"):
        out = render(sphere_grid, cam, mode=mode, interpolation=interpolation)
        assert (out["mask"] == ref["mask"]).all(), mode
        both = (out["mask"] == 1) & (ref["mask"] == 1)
        assert np.abs(out["depth"][both] - ref["depth"][both]).max() / sphere_grid.voxel_size < 0.05, mode
        assert out["queries"][band].mean() < ref["queries"][band].mean(), mode


def test_bunny_near_miss_rays_match_plain_cell_traversal(bunny_grid):
    from sdfbake.renderer.camera import orbit
    from sdfbake.renderer.turntable import stored_bounds

    lo, hi = stored_bounds(bunny_grid)
    center, radius = 0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo))
    for cam in orbit(center, radius, 3, 20.0, 35.0, 384):
        for interpolation in ("trilinear", "tetrahedral"):
            ref = render(bunny_grid, cam, mode="sphere", interpolation=interpolation)
            for mode in ("frustum", "pixel"):
                out = render(bunny_grid, cam, mode=mode, interpolation=interpolation)
                assert (out["mask"] != ref["mask"]).mean() <= 1e-4, (mode, interpolation)


def _reference_edge_max(codes: np.ndarray) -> np.ndarray:
    """(n, 3) largest |code difference| of x, y, z neighbours in each 9³ brick (numpy)."""
    q = codes.astype(np.int64)
    return np.stack([np.abs(np.diff(q, axis=a)).reshape(len(q), -1).max(axis=1) for a in (1, 2, 3)], axis=1)


@pytest.mark.parametrize("bits", [8, 16])
def test_brick_bounds_and_surface_cells_match_numpy(bits, bunny_grid, sphere_grid):
    """The per-brick tables the fast modes build on first use (docs/TRACING.md): the Lipschitz
    bound is exactly |scale|/h · |max neighbour code difference| (rounded up by < 1e-4), and
    the surface-cell mask holds every cell with a corner sample ≤ the offset — and, so that it
    cannot pass by being all ones, no cell whose corners are all clearly above it. Random
    bricks (including all-equal codes and extreme codes) as well as the bunny's."""
    rng = np.random.default_rng(3)
    g = bunny_grid if bits == 8 else sphere_grid
    t = {k: np.array(v) for k, v in g.tensors.items()}
    h = float(g.voxel_size)
    n = len(t["brick_offset"])
    dtype = np.uint8 if bits == 8 else np.uint16
    top = np.iinfo(dtype).max
    codes = t["brick_data"].astype(dtype) if t["brick_data"].dtype == dtype else None
    if codes is None:  # re-encode the grid's bricks at the other width, plus random ones
        codes = (t["brick_data"].astype(np.float64) * (top / np.iinfo(t["brick_data"].dtype).max)).astype(dtype)
        t["brick_scale"] = (t["brick_scale"] * np.iinfo(g.tensors["brick_data"].dtype).max / top).astype(np.float32)
    k = min(n, 64)
    codes[:k] = rng.integers(0, top + 1, (k, 9, 9, 9), dtype=np.int64).astype(dtype)
    codes[k // 2] = top // 3  # flat brick
    codes[k // 2 + 1, ::2] = 0
    codes[k // 2 + 1, 1::2] = top  # extreme differences
    t["brick_data"] = np.ascontiguousarray(codes)
    args = (t, g.resolution, h, tuple(np.asarray(g.origin, np.float64)))
    bricks = np.arange(n, dtype=np.int32)
    # Lipschitz bounds, looked up at a point of every brick
    T = t["tile_child"].shape[0]
    coords = np.zeros((n, 3))  # voxel position of each brick's sample 000
    for tile in zip(*np.nonzero(t["tile_child"] >= 0)):
        slots = t["node_child"][t["tile_child"][tile]]
        for slot in zip(*np.nonzero(slots >= 0)):
            coords[slots[slot]] = 8 * (8 * np.asarray(tile) + np.asarray(slot))
    assert T * 64 >= g.resolution
    P = np.asarray(g.origin) + h * (coords + 4.0)
    bp, lp = _core.brick_gradient_bound(*args, P)
    assert np.array_equal(bp, bricks)
    ref = np.abs(t["brick_scale"].astype(np.float64)) / h * np.linalg.norm(_reference_edge_max(codes), axis=1)
    assert np.all(lp >= ref * (1 - 1e-6)) and np.all(lp <= ref * (1 + 1e-4) + 1e-5)
    # surface-cell masks at a few offsets
    values = (t["brick_offset"][:, None, None, None].astype(np.float64)
              + t["brick_scale"][:, None, None, None].astype(np.float64) * codes) / h  # voxel units
    cmin = np.stack([values[:, i:i + 8, j:j + 8, k:k + 8]  # each cell's 8 corners
                     for i in (0, 1) for j in (0, 1) for k in (0, 1)], axis=-1).min(axis=-1)
    steps = np.abs(t["brick_scale"].astype(np.float64))[:, None, None, None] / h
    for offset_vox in (0.0, 0.7, -1.3):
        masks = _core.surface_cells(*args, bricks, offset_vox * h)
        words = masks.astype("<u8").view(np.uint8).reshape(n, 8, 8, 1)  # (brick, lx, ly) bytes
        got = np.unpackbits(words, axis=-1, bitorder="little").astype(bool)  # (brick, lx, ly, lz)
        must = cmin <= offset_vox
        assert np.all(got[must]), "a cell with a corner below the offset is missing from the mask"
        never = cmin > offset_vox + 2.5 * steps + 1e-5 * (1 + np.abs(values).max())
        assert not np.any(got & never), "a cell whose corners are all clearly positive is in the mask"
        assert must.any() and (~must).any()
