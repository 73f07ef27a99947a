"""OpenVDB I/O: our grid → .vdb → OpenVDB's own accessor / our arrays, and meshToLevelSet.

The fixture is a hand-built sphere grid (docs/FORMAT.md) so these tests need neither the bake
nor the tile stage: N = 128 over [-1, 1]³ (h = 1/64), a sphere of radius 0.3 at
(-0.5, -0.5, -0.5), i.e. inside tile (0, 0, 0); the other seven tiles are far field.
"""

from __future__ import annotations

import math
import types

import numpy as np
import pytest

from sdfbake.renderer import _core, vdb

N = 128
ORIGIN = np.array([-1.0, -1.0, -1.0])
H = 2.0 / N
CENTRE = np.array([-0.5, -0.5, -0.5])
RADIUS = 0.3
BAND_VOXELS = 3.0
HALF_EPS = 2.0**-11  # float16 relative precision (round to nearest)


def sphere_sdf(p: np.ndarray) -> np.ndarray:
    return np.linalg.norm(p - CENTRE, axis=-1) - RADIUS


def sample_world(ijk: np.ndarray) -> np.ndarray:
    return ORIGIN + H * np.asarray(ijk, dtype=np.float64)


def build_sphere_grid(bits: int = 16) -> dict[str, np.ndarray]:
    """FORMAT.md tensors of the sphere: stored bricks by the band rule, 8/16-bit quantized."""
    b_axis = N // 8
    t_axis = -(-b_axis // 8)
    band = BAND_VOXELS * H
    slack = 4 * math.sqrt(3) * H
    bidx = np.stack(np.meshgrid(*[np.arange(b_axis)] * 3, indexing="ij"), axis=-1)
    d_centre = sphere_sdf(sample_world(bidx * 8 + 4))
    stored = np.abs(d_centre) - slack <= band
    tile_child = np.full((t_axis,) * 3, -1, np.int32)
    tile_value = np.zeros((t_axis,) * 3, np.float32)
    node_coord, node_child, node_value, bricks = [], [], [], []
    qmax = (1 << bits) - 1
    local = np.stack(np.meshgrid(*[np.arange(9)] * 3, indexing="ij"), axis=-1)
    for tx in range(t_axis):
        for ty in range(t_axis):
            for tz in range(t_axis):
                sl = tuple(slice(c * 8, c * 8 + 8) for c in (tx, ty, tz))
                if not stored[sl].any():
                    bound = np.abs(d_centre[sl]).min() - 4 * 8 * math.sqrt(3) * H
                    tile_value[tx, ty, tz] = math.copysign(bound, d_centre[sl].max())
                    continue
                tile_child[tx, ty, tz] = len(node_coord)
                node_coord.append((tx, ty, tz))
                child = np.full((8, 8, 8), -1, np.int32)
                value = np.zeros((8, 8, 8), np.float32)
                for lx, ly, lz in np.ndindex(8, 8, 8):
                    b = np.array([tx * 8 + lx, ty * 8 + ly, tz * 8 + lz])
                    if stored[tuple(b)]:
                        child[lx, ly, lz] = len(bricks)
                        bricks.append(sphere_sdf(sample_world(b * 8 + local)).astype(np.float32))
                    else:
                        dc = d_centre[tuple(b)]
                        value[lx, ly, lz] = math.copysign(abs(dc) - slack, dc)
                node_child.append(child)
                node_value.append(value)
    exact = np.stack(bricks)
    lo = exact.reshape(len(bricks), -1).min(axis=1).astype(np.float32)
    hi = exact.reshape(len(bricks), -1).max(axis=1).astype(np.float32)
    scale = ((hi - lo) / qmax).astype(np.float32)
    q = np.rint((exact - lo[:, None, None, None]) / scale[:, None, None, None])
    dtype = np.uint8 if bits == 8 else np.uint16
    # Shrunk by one float16 ulp so that rounding to float16 never raises a lower bound.
    nv = (np.stack(node_value) * (1 - 2.0**-10)).astype(np.float16)
    return {
        "tile_child": tile_child,
        "tile_value": tile_value,
        "node_coord": np.array(node_coord, np.int32).reshape(-1, 3),
        "node_child": np.stack(node_child),
        "node_value": nv,
        "brick_data": np.clip(q, 0, qmax).astype(dtype),
        "brick_offset": lo,
        "brick_scale": scale,
    }


def dequantized(t: dict[str, np.ndarray]) -> np.ndarray:
    q = t["brick_data"].astype(np.float32)
    return t["brick_offset"][:, None, None, None] + t["brick_scale"][:, None, None, None] * q


def stored_samples(t: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ijk (m, 3), d (m,), tol (m,)) of every stored sample, apron included.

    An apron sample is also its neighbour brick's sample, quantized there with another
    scale; the VDB voxel keeps one of the two, so ``tol`` allows one quantization step there.
    """
    ijk, d, tol = [], [], []
    values = dequantized(t)
    local = np.stack(np.meshgrid(*[np.arange(9)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    apron = (local == 8).any(axis=1)
    for node, (tx, ty, tz) in enumerate(t["node_coord"]):
        for slot in zip(*np.nonzero(t["node_child"][node] >= 0)):
            b = np.array([tx, ty, tz]) * 8 + np.array(slot)
            brick = t["node_child"][node][slot]
            ijk.append(b * 8 + local)
            d.append(values[brick].reshape(-1))
            tol.append(np.where(apron, t["brick_scale"].max(), 0.0))
    d = np.concatenate(d)
    tol = np.abs(d) * HALF_EPS + 1e-7 + np.concatenate(tol)
    return np.concatenate(ijk).astype(np.int32), d, tol


METADATA = {
    "format": "sdfbake-grid",
    "resolution": str(N),
    "voxel_size": repr(H),
    "origin": "[-1.0, -1.0, -1.0]",
    "band_voxels": str(BAND_VOXELS),
    "source_sha256": "ab" * 32,
    "source_name": "sphere.obj",
}


@pytest.fixture(scope="module")
def sphere_tensors() -> dict[str, np.ndarray]:
    return build_sphere_grid(16)


@pytest.fixture(scope="module")
def sphere_vdb(tmp_path_factory, sphere_tensors) -> str:
    path = tmp_path_factory.mktemp("vdb") / "sphere.vdb"
    grid = types.SimpleNamespace(tensors=sphere_tensors, metadata=dict(METADATA))
    stats = vdb.write_vdb(path, grid)
    assert stats["active_voxels"] > 0
    return str(path)


def read_sample(arrays: dict, ijk: np.ndarray) -> np.ndarray:
    """Value of read-back arrays at our sample indices (stored sample, else far value)."""
    n = arrays["resolution"]
    out = np.empty(len(ijk), np.float32)
    for p, s in enumerate(ijk):
        b = np.minimum(s // 8, n // 8 - 1)
        t = b // 8
        node = arrays["tile_child"][tuple(t)]
        if node < 0:
            out[p] = arrays["tile_value"][tuple(t)]
            continue
        child = arrays["node_child"][node][tuple(b % 8)]
        if child < 0:
            out[p] = arrays["node_value"][node][tuple(b % 8)]
        else:
            out[p] = arrays["brick_values"][child][tuple(s - 8 * b)]
    return out


# ---- write, then OpenVDB's own view ------------------------------------------------------------


def test_written_grid_is_a_half_float_level_set_with_our_transform(sphere_vdb):
    info = vdb.inspect_vdb(sphere_vdb)
    assert info["grid_name"] == "sdf"
    assert info["grid_class"] == "level set"
    assert info["value_type"] == "float"
    assert info["save_float_as_half"]
    assert info["background"] == pytest.approx(BAND_VOXELS * H, rel=1e-6)
    expected = np.diag([H, H, H, 1.0])
    expected[:3, 3] = ORIGIN
    np.testing.assert_allclose(info["index_to_world"], expected, atol=1e-12)
    assert info["metadata"]["source_sha256"] == "ab" * 32
    assert info["metadata"]["source_name"] == "sphere.obj"


def test_transform_maps_voxel_to_our_sample_position(sphere_vdb):
    ijk = np.array([[0, 0, 0], [1, 2, 3], [64, 17, 128], [-5, 200, 7]], np.int32)
    _, _, world = vdb.probe_vdb(sphere_vdb, ijk)
    np.testing.assert_allclose(world, sample_world(ijk), atol=1e-12)


def test_active_voxels_hold_the_band_samples_in_half_precision(sphere_vdb, sphere_tensors):
    ijk, d, tol = stored_samples(sphere_tensors)
    values, active, _ = vdb.probe_vdb(sphere_vdb, ijk)
    bg = BAND_VOXELS * H
    clear = np.abs(np.abs(d) - bg) > tol  # away from the activity threshold itself
    np.testing.assert_array_equal(active[clear], (np.abs(d) < bg)[clear])
    inside_band = active & clear
    assert inside_band.sum() > 1000
    err = np.abs(values[inside_band] - d[inside_band])
    assert np.all(err <= tol[inside_band]), (err - tol[inside_band]).max()
    # Inactive samples: ±background with the sample's sign (a level set's convention).
    off = ~active & clear
    np.testing.assert_allclose(values[off], np.sign(d[off]) * bg, rtol=HALF_EPS)


def test_far_field_signs_inside_negative_outside_positive(sphere_vdb):
    bg = BAND_VOXELS * H
    centre_ijk = np.rint((CENTRE - ORIGIN) / H).astype(np.int32)
    inside = np.array([centre_ijk, centre_ijk + [6, 0, 0], centre_ijk - [0, 7, 3]], np.int32)
    outside = np.array([[120, 120, 120], [0, 0, 0], [100, 10, 60], [128, 128, 128],
                        [5000, -300, 20]], np.int32)
    v_in, a_in, _ = vdb.probe_vdb(sphere_vdb, inside)
    v_out, a_out, _ = vdb.probe_vdb(sphere_vdb, outside)
    assert not a_in.any() and not a_out.any()
    np.testing.assert_allclose(v_in, -bg, rtol=HALF_EPS)
    np.testing.assert_allclose(v_out, bg, rtol=HALF_EPS)


def test_write_is_atomic_and_leaves_no_temporary(tmp_path, sphere_tensors):
    path = tmp_path / "out.vdb"
    vdb.write_level_set_arrays(path, sphere_tensors, METADATA, band_voxels=2.0)
    assert [p.name for p in tmp_path.iterdir()] == ["out.vdb"]
    assert vdb.inspect_vdb(path)["background"] == pytest.approx(2.0 * H, rel=1e-6)


def test_eight_bit_grid_round_trips(tmp_path):
    tensors = build_sphere_grid(8)
    path = tmp_path / "s8.vdb"
    vdb.write_level_set_arrays(path, tensors, METADATA)
    ijk, d, tol = stored_samples(tensors)
    values, active, _ = vdb.probe_vdb(path, ijk)
    assert active.sum() > 1000
    err = np.abs(values[active] - d[active])
    assert np.all(err <= tol[active]), (err - tol[active]).max()


# ---- read back into our layout -------------------------------------------------------------------


def test_read_back_agrees_with_the_stored_samples_in_the_band(sphere_vdb, sphere_tensors):
    arrays = vdb.read_level_set(sphere_vdb)
    h = arrays["voxel_size"]
    assert h == pytest.approx(H, rel=1e-12)
    n = arrays["resolution"]
    assert n % 8 == 0 and n > 0
    offset = np.array(arrays["index_offset"])
    assert np.all(offset % 8 == 0)
    np.testing.assert_allclose(arrays["origin"], ORIGIN + H * offset, atol=1e-12)
    assert arrays["metadata"]["source_sha256"] == "ab" * 32

    ijk, d, tol = stored_samples(sphere_tensors)
    bg = BAND_VOXELS * H
    band = np.abs(d) < bg - tol
    ours = ijk[band] - offset  # the same world point in the read grid's sample indices
    assert np.all(ours >= 0) and np.all(ours <= n)
    got = read_sample(arrays, ours)
    err = np.abs(got - d[band])
    assert np.all(err <= tol[band]), (err - tol[band]).max()


def test_read_back_far_field_and_numbering(sphere_vdb):
    arrays = vdb.read_level_set(sphere_vdb)
    offset = np.array(arrays["index_offset"])
    centre = np.rint((CENTRE - ORIGIN) / H).astype(int) - offset
    far = arrays["far_bound"]
    assert 0 < far < arrays["background"]
    assert read_sample(arrays, centre[None])[0] == pytest.approx(-far, rel=1e-6)
    corner = np.array([[0, 0, 0]])
    assert read_sample(arrays, corner)[0] > 0
    # Nodes in x, y, z order of tile coordinates; bricks numbered in node then slot order.
    coords = [tuple(c) for c in arrays["node_coord"]]
    assert coords == sorted(coords)
    children = arrays["node_child"].reshape(-1)
    np.testing.assert_array_equal(children[children >= 0], np.arange(len(arrays["brick_values"])))
    t = arrays["tile_child"]
    assert sorted(t[t >= 0].tolist()) == list(range(len(coords)))
    # Far bricks never sit where the band is: every stored brick's bound is 0.
    nv = arrays["node_value"]
    assert np.all(nv[arrays["node_child"] >= 0] == 0)
    assert np.all(np.abs(nv[arrays["node_child"] < 0]) >= far * (1 - 1e-6))


# ---- OpenVDB's meshToLevelSet -------------------------------------------------------------


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: vertices (n, 3) float64, faces (m, 3) int32, outward winding."""
    p = (1 + 5**0.5) / 2
    v = [(-1, p, 0), (1, p, 0), (-1, -p, 0), (1, -p, 0), (0, -1, p), (0, 1, p),
         (0, -1, -p), (0, 1, -p), (p, 0, -1), (p, 0, 1), (-p, 0, -1), (-p, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
         (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
         (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(x, float) / np.linalg.norm(x) for x in v]
    for _ in range(subdivisions):
        mid: dict[tuple[int, int], int] = {}

        def midpoint(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in mid:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                mid[key] = len(verts) - 1
            return mid[key]

        nf = []
        for a, b, c in f:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            nf += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        f = nf
    return np.array(verts), np.array(f, np.int32)


def test_mesh_to_level_set_matches_the_sphere(tmp_path):
    v, f = icosphere(4)
    r = 0.5
    h = 1.0 / 64
    path = tmp_path / "ico.vdb"
    stats = vdb.mesh_to_level_set(v * r, f, h, 3.0, path=path)
    assert stats["active_voxels"] > 0 and stats["leaf_count"] > 0
    assert stats["seconds"] > 0
    assert vdb.inspect_vdb(path)["grid_class"] == "level set"
    arrays = vdb.read_level_set(path)
    local = np.stack(np.meshgrid(*[np.arange(9)] * 3, indexing="ij"), axis=-1)
    worlds, values = [], []
    for node, t in enumerate(arrays["node_coord"]):
        for slot in zip(*np.nonzero(arrays["node_child"][node] >= 0)):
            b = t * 8 + np.array(slot)
            worlds.append(np.array(arrays["origin"]) + h * (b * 8 + local).reshape(-1, 3))
            values.append(arrays["brick_values"][arrays["node_child"][node][slot]].reshape(-1))
    p = np.concatenate(worlds)
    d = np.concatenate(values)
    band = np.abs(d) < 2.5 * h
    assert band.sum() > 1000
    exact = np.linalg.norm(p[band], axis=1) - r
    # Flat facets sit up to r (1 - cos(edge / 2r)) inside the sphere (~1e-4 here) + half floats.
    assert np.abs(d[band] - exact).max() < 0.1 * h
    assert np.abs(d[band]).min() < 0.5 * h  # samples right at the surface read near zero


def test_mesh_to_level_set_without_a_path_and_float32_int64_input():
    v, f = icosphere(2)
    stats = vdb.mesh_to_level_set(v.astype(np.float32), f.astype(np.int64), 1 / 32, 2.0)
    assert stats["active_voxels"] > 0 and stats["write_seconds"] == 0


def test_mesh_to_level_set_rejects_bad_input():
    v, f = icosphere(1)
    with pytest.raises(TypeError, match="faces: expected dtype int32 or int64"):
        vdb.mesh_to_level_set(v, f.astype(np.float32), 0.1)
    with pytest.raises(ValueError, match=r"vertices: expected shape \(\*, 3\)"):
        vdb.mesh_to_level_set(v[:, :2], f, 0.1)
    bad = f.copy()
    bad[3, 1] = len(v)
    with pytest.raises(RuntimeError, match="face 3 has vertex index"):
        vdb.mesh_to_level_set(v, bad, 0.1)


# ---- errors --------------------------------------------------------------------------------------


def test_missing_file_names_the_file(tmp_path):
    path = tmp_path / "nope.vdb"
    with pytest.raises(FileNotFoundError, match="nope.vdb"):
        vdb.read_level_set(path)
    with pytest.raises(vdb.VdbError, match=r"nope\.vdb: no such file"):
        _core.read_level_set(str(path))


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("fog", r"'density' is a fog volume, not a level set"),
        ("int", r"no float grid in the file \(grids: 'labels' \(int32\)\)"),
        ("rotated", r"not a uniform, axis-aligned scale"),
    ],
)
def test_refused_vdb_files_raise_a_clear_error(tmp_path, kind, message):
    path = tmp_path / f"{kind}.vdb"
    _core._write_test_fixture(str(path), kind)
    with pytest.raises(vdb.VdbError, match=message) as err:
        vdb.read_level_set(path)
    assert str(err.value).startswith(str(path))
    assert isinstance(err.value, RuntimeError)


def test_not_a_vdb_file_and_unknown_grid_name(tmp_path, sphere_vdb):
    junk = tmp_path / "junk.vdb"
    junk.write_bytes(b"this is not a vdb file at all")
    with pytest.raises(vdb.VdbError, match="junk.vdb: cannot read the VDB file"):
        vdb.read_level_set(junk)
    with pytest.raises(vdb.VdbError, match=r"no grid named 'density' \(grids: 'sdf' \(float\)\)"):
        vdb.read_level_set(sphere_vdb, grid_name="density")


def test_bindings_check_grid_arrays(tmp_path, sphere_tensors):
    bad = dict(sphere_tensors)
    bad["tile_child"] = bad["tile_child"].astype(np.int64)
    with pytest.raises(TypeError, match="tile_child: expected dtype int32"):
        vdb.write_level_set_arrays(tmp_path / "a.vdb", bad, METADATA)
    bad = dict(sphere_tensors)
    bad["brick_offset"] = bad["brick_offset"][:-1]
    with pytest.raises(ValueError, match=r"brick_offset: expected shape \(\d+,\), got"):
        vdb.write_level_set_arrays(tmp_path / "b.vdb", bad, METADATA)
    bad = dict(sphere_tensors)
    bad["node_child"] = np.asfortranarray(bad["node_child"])
    with pytest.raises(TypeError, match="C-contiguous"):
        vdb.write_level_set_arrays(tmp_path / "c.vdb", bad, METADATA)
    bad = dict(sphere_tensors)
    del bad["brick_scale"]
    with pytest.raises(ValueError, match="missing 'brick_scale'"):
        vdb.write_level_set_arrays(tmp_path / "d.vdb", bad, METADATA)
    bad = dict(sphere_tensors)
    bad["node_child"] = bad["node_child"].copy()
    bad["node_child"].flat[0] = 10**6
    with pytest.raises(ValueError, match="node_child index out of range"):
        vdb.write_level_set_arrays(tmp_path / "e.vdb", bad, METADATA)
    assert not any(tmp_path.iterdir())  # failed writes leave nothing behind


def test_write_vdb_from_a_loaded_grid_agrees_with_its_sampler(tmp_path, sphere_tensors):
    """The adapter on the pipeline's own Grid (parsed metadata: ints, floats, ndarrays)."""
    grid_mod = pytest.importorskip("sdfbake.pipeline.grid")
    meta = {"resolution": N, "voxel_size": H, "origin": ORIGIN.copy(), "bits": 16,
            "band_voxels": BAND_VOXELS, "world_from_canonical": np.eye(4),
            "source_sha256": "cd" * 32}
    grid = grid_mod.Grid(tmp_path / "sphere.safetensors", meta, sphere_tensors)
    path = tmp_path / "sphere.vdb"
    vdb.write_vdb(path, grid)
    assert vdb.inspect_vdb(path)["metadata"]["world_from_canonical"].startswith("[[1.0, 0.0")
    ijk = np.stack(np.meshgrid(*[np.arange(0, N + 1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    values, active, world = vdb.probe_vdb(path, ijk)
    ref = grid.sample(world)
    assert active.sum() > 1000
    np.testing.assert_allclose(values[active], ref[active], rtol=HALF_EPS, atol=1e-5)
    np.testing.assert_array_equal(np.sign(values[~active]), np.sign(ref[~active]))


def test_load_grid_opens_a_vdb_level_set_as_a_grid(tmp_path):
    """A .vdb from OpenVDB's own mesher (what Houdini/Blender write) loads and samples as a Grid."""
    from meshes import icosphere

    import sdfbake

    V, F = icosphere(4)
    V = V * 0.4 + 0.5
    path = tmp_path / "ico.vdb"
    vdb.mesh_to_level_set(V, F, 1 / 128, 3.0, path=str(path))
    grid = sdfbake.load_grid(path)
    assert grid.bits == 16 and grid.n_bricks > 0
    rng = np.random.default_rng(3)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = 0.4 + rng.uniform(-0.015, 0.015, len(d))
    got = grid.sample(0.5 + d * r[:, None])
    # the icosphere is within 0.1 voxel of the sphere; OpenVDB's band is exact to ~0.05 voxel
    assert np.abs(got - (r - 0.4)).max() < 0.2 / 128
    deep = grid.sample(0.5 + d[:50] * 0.05)
    assert np.all(deep < 0) and np.all(np.abs(deep) <= 0.35 + 1e-9)  # conservative inside


def test_load_grid_refuses_a_fog_volume_with_a_clear_error(tmp_path):
    import sdfbake
    from sdfbake.pipeline.grid import GridFormatError

    path = tmp_path / "fog.vdb"
    _core._write_test_fixture(str(path), "fog")
    with pytest.raises(GridFormatError, match="fog.vdb"):
        sdfbake.load_grid(path)
