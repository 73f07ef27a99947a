"""The grid loader (pipeline/grid.py): round trip, queries, and untrusted input."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_tile import sphere_distance, sphere_sparse, world_matrix

from sdfbake.pipeline import tile
from sdfbake.pipeline.grid import Grid, GridFormatError, info_text, load_grid

CENTRE, RADIUS = (0.51, 0.49, 0.503), 0.37
# powers of two: lattice points are exact in floating point (to_dense == sample at them)
SCALE, SHIFT = 2.0, (-1.0, 0.5, 0.25)


def write(path, sparse, bits=8, scale=SCALE, shift=SHIFT):
    tensors, meta, report = tile.quantize(
        sparse, bits, world_matrix(scale, shift), source_sha256="0" * 64, source_name="ball.obj"
    )
    tile.write_grid(path, tensors, meta)
    return tensors, report


@pytest.fixture(scope="module")
def sphere64():
    return sphere_sparse(64, CENTRE, RADIUS)


@pytest.fixture(scope="module")
def small_file(tmp_path_factory):
    """A small valid grid (N=16, a few bricks) for the corruption tests."""
    path = tmp_path_factory.mktemp("small") / "small.safetensors"
    write(path, sphere_sparse(16, (0.5, 0.5, 0.5), 0.3, band_voxels=1.0))
    return path


def exact_trilinear(sparse, points_world, scale=SCALE, shift=SHIFT):
    """Trilinear of the float32 exact samples (canonical → world), the obvious slow way."""
    return sparse.sample((points_world - np.asarray(shift)) / scale) * scale


def brick_points(sparse, rng, count, scale=SCALE, shift=SHIFT):
    """Random world points strictly inside random stored bricks."""
    b = rng.integers(0, sparse.brick_coord.shape[0], count)
    local = rng.uniform(1e-6, 8 - 1e-6, (count, 3))
    canonical = (sparse.brick_coord[b] * 8 + local) * sparse.voxel_size
    return canonical * scale + np.asarray(shift)


# ---- round trip -------------------------------------------------------------------------------------


@pytest.mark.parametrize("bits", [8, 16])
def test_sample_matches_exact_trilinear_within_reported_bound(sphere64, tmp_path, bits):
    path = tmp_path / "g.safetensors"
    _, report = write(path, sphere64, bits)
    grid = load_grid(path)
    h = SCALE / 64
    assert grid.voxel_size == h and grid.resolution == 64 and grid.bits == bits
    rng = np.random.default_rng(1)
    p = brick_points(sphere64, rng, 20000)
    err = np.abs(grid.sample(p) - exact_trilinear(sphere64, p)) / h
    # trilinear weights sum to 1: the error is at most the worst sample error
    assert err.max() <= report.quant_max_error_voxels + 1e-9
    assert err.max() <= (0.1 if bits == 8 else 1e-3)
    assert err.max() > 0.2 * report.quant_max_error_voxels  # the test can see quantization
    assert float(grid.metadata["quant_max_error_voxels"]) == report.quant_max_error_voxels


def test_far_field_is_conservative_and_outside_is_marked(sphere64, tmp_path):
    path = tmp_path / "g.safetensors"
    write(path, sphere64)
    grid = load_grid(path)
    rng = np.random.default_rng(2)
    lo, hi = grid.bounds
    p = rng.uniform(lo, hi, (40000, 3))
    v = grid.sample(p)
    d = sphere_distance((p - np.asarray(SHIFT)) / SCALE, CENTRE, RADIUS) * SCALE
    owner = np.minimum(np.floor((p - lo) / grid.voxel_size / 8).astype(int), 7)
    stored = {tuple(c) for c in grid.brick_coords.tolist()}
    far = np.array([tuple(c) not in stored for c in owner.tolist()])
    assert far.sum() > 10000 and (~far).sum() > 1000
    assert (np.abs(v[far]) <= np.abs(d[far])).all()
    assert (np.sign(v[far]) == np.sign(d[far])).all()
    assert (np.abs(v[far]) > 0.9 * grid.metadata["band_voxels"] * grid.voxel_size).all()
    assert np.isfinite(v).all()
    # the domain is closed: both faces are inside; a hair beyond is outside
    edge = np.array([lo, hi, lo - 1e-9, hi + [0, 0, 1e-9]])
    out = grid.sample(edge, outside=-7.0)
    assert np.isfinite(out[:2]).all() and (out[2:] == -7.0).all()
    assert np.isnan(grid.sample(np.array([[np.nan, 0.0, 0.0]]))).all()


def test_gradient_is_the_derivative_of_sample(sphere64, tmp_path):
    path = tmp_path / "g.safetensors"
    write(path, sphere64, 16)
    grid = load_grid(path)
    rng = np.random.default_rng(3)
    p = brick_points(sphere64, rng, 500)
    eps = 1e-7
    g = grid.gradient(p)
    numeric = np.stack(
        [(grid.sample(p + eps * e) - grid.sample(p - eps * e)) / (2 * eps) for e in np.eye(3)],
        axis=1,
    )
    ok = np.isfinite(numeric).all(axis=1)
    assert ok.mean() > 0.9 and np.allclose(g[ok], numeric[ok], atol=1e-5)
    assert np.allclose(np.linalg.norm(g, axis=1), 1.0, atol=0.05)  # a distance field
    assert np.isnan(grid.gradient(np.array([grid.bounds[1] + 1.0]))).all()


def test_safetensors_library_reads_the_same(sphere64, tmp_path):
    from safetensors import safe_open
    from safetensors.numpy import load_file

    path = tmp_path / "g.safetensors"
    tensors, _ = write(path, sphere64)
    grid = load_grid(path)
    theirs = load_file(path)
    on_disk = tile.file_tensors(tensors)
    assert sorted(theirs) == sorted(on_disk) and sorted(grid.tensors) == sorted(tensors)
    for name in on_disk:
        assert theirs[name].dtype == on_disk[name].dtype
        assert np.array_equal(theirs[name], on_disk[name]), name
    for name in tensors:
        assert np.array_equal(grid.tensors[name], tensors[name]), name
        if name != "node_child":  # decoded from node_child_rel + node_first_brick (small)
            assert not grid.tensors[name].flags.writeable and not grid.tensors[name].flags.owndata
        assert grid.tensors[name].flags.aligned
    with safe_open(path, framework="numpy") as f:
        raw = f.metadata()
    assert raw["format"] == "sdfbake-grid" and json.loads(raw["resolution"]) == grid.resolution


def test_metadata_parsed_and_complete(sphere64, tmp_path):
    path = tmp_path / "g.safetensors"
    write(path, sphere64)
    grid = load_grid(path)
    m = grid.metadata
    assert m["resolution"] == 64 and m["bits"] == 8 and m["band_voxels"] == 3.0
    assert np.array_equal(grid.origin, SHIFT)
    assert np.array_equal(grid.world_from_canonical, world_matrix(SCALE, SHIFT))
    assert m["source_name"] == "ball.obj" and len(m["data_sha256"]) == 64
    assert 0 < m["quant_rms_error_voxels"] <= m["quant_max_error_voxels"] <= 0.1
    assert m["surface_shift_max_voxels"] <= 0.1
    assert np.array_equal(grid.brick_coords, sphere64.brick_coord)
    coords, values = next(iter(grid.bricks()))
    assert values.shape == (9, 9, 9) and tuple(coords) == tuple(sphere64.brick_coord[0])
    text = info_text(grid)
    for needle in (
        "64³",
        "voxel size",
        "world bounds",
        f"{grid.n_bricks} stored",
        "nodes",
        "per stored-brick voxel",
        "bits            8",
        "ball.obj",
    ):
        assert needle in text, needle
    assert "resolution=64" in repr(grid) and "bricks=" in repr(grid)


def test_to_dense_equals_sample_at_the_lattice(tmp_path):
    sparse = sphere_sparse(32, (0.45, 0.55, 0.5), 0.31, band_voxels=2.0)
    path = tmp_path / "g.safetensors"
    write(path, sparse)
    grid = load_grid(path)
    dense = grid.to_dense()
    assert dense.shape == (33, 33, 33) and dense.dtype == np.float32
    ijk = np.stack(np.meshgrid(*[np.arange(33)] * 3, indexing="ij"), -1).reshape(-1, 3)
    lattice = grid.origin + grid.voxel_size * ijk
    assert np.array_equal(dense.reshape(-1), grid.sample(lattice).astype(np.float32))
    assert (dense < 0).any() and (dense > 0).any()
    with pytest.raises(ValueError, match="max_cells"):
        grid.to_dense(max_cells=1000)


def test_bytes_identical_on_rewrite(sphere64, tmp_path):
    write(tmp_path / "a.safetensors", sphere64)
    write(tmp_path / "b.safetensors", sphere_sparse(64, CENTRE, RADIUS))
    assert (tmp_path / "a.safetensors").read_bytes() == (tmp_path / "b.safetensors").read_bytes()


def test_dispatch(tmp_path):
    with pytest.raises(GridFormatError, match="unknown extension"):
        load_grid(tmp_path / "x.npz")
    with pytest.raises(GridFormatError, match="cannot read"):
        load_grid(tmp_path / "missing.safetensors")
    if importlib.util.find_spec("sdfbake.renderer.vdb") is None:
        with pytest.raises(RuntimeError, match="read_level_set"):
            load_grid(tmp_path / "x.vdb")


# ---- untrusted input --------------------------------------------------------------------------------


def split(path):
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


def join(header, data, pad=True):
    text = json.dumps(header).encode()
    if pad:
        text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + data


def expect_error(path, blob, match, verify=True):
    path.write_bytes(blob)
    with pytest.raises(GridFormatError, match=match) as info:
        load_grid(path, verify=verify)
    assert str(path) in str(info.value)


def test_truncated_prefixes(small_file, tmp_path):
    raw = small_file.read_bytes()
    bad = tmp_path / "t.safetensors"
    for tenth in range(10):
        expect_error(
            bad,
            raw[: len(raw) * tenth // 10],
            "shorter than|header length|outside the data section|bytes after",
        )
    expect_error(bad, raw[:-1], "outside the data section")


def test_header_damage(small_file, tmp_path):
    raw = small_file.read_bytes()
    header, data = split(small_file)
    bad = tmp_path / "h.safetensors"
    expect_error(bad, (len(raw)).to_bytes(8, "little") + raw[8:], "does not fit in the file")
    expect_error(bad, (2**64 - 1).to_bytes(8, "little") + raw[8:], "does not fit in the file")
    n = int.from_bytes(raw[:8], "little")
    expect_error(bad, raw[:8] + b"x" + raw[9 : 8 + n] + data, "not valid JSON")
    expect_error(bad, raw[:8] + b"\xff" + raw[9:], "not UTF-8")
    expect_error(bad, join([1, 2], data), "must be a JSON object")
    deep = b"[" * 100000 + b"]" * 100000
    expect_error(bad, len(deep).to_bytes(8, "little") + deep, "not valid JSON")
    nan = json.dumps(header).replace('"data_offsets": [0,', '"data_offsets": [NaN,').encode()
    expect_error(bad, len(nan).to_bytes(8, "little") + nan + data, "not valid JSON|data_offsets")


def mutate(small_file, change):
    header, data = split(small_file)
    change(header)
    return join(header, data)


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda h: h["tile_value"].update(data_offsets=[0, 10**9]), "outside the data section"),
        (
            lambda h: h["tile_value"].update(
                data_offsets=[
                    h["node_child_rel"]["data_offsets"][0],
                    h["node_child_rel"]["data_offsets"][0] + 4,
                ]
            ),
            "overlaps|bytes for shape|unused bytes",
        ),
        (
            lambda h: h["tile_value"].update(data_offsets=h["tile_child"]["data_offsets"]),
            "overlaps",
        ),
        (lambda h: h["tile_value"].update(dtype="F64"), "bytes for shape"),
        (lambda h: h["tile_value"].update(dtype="I32"), "dtype int32, expected float32"),
        (lambda h: h["tile_value"].update(dtype="Q7"), "unknown dtype"),
        (
            lambda h: h["brick_offset"].update(shape=[h["brick_offset"]["shape"][0] // 2, 2]),
            "shape",
        ),
        (lambda h: h["node_child_rel"].update(shape=[-1, 8, 8, 8]), "non-negative integers"),
        (lambda h: h["node_child_rel"].update(shape=[True, 8, 8, 8]), "non-negative integers"),
        (lambda h: h["node_first_brick"].update(dtype="I16"), "bytes for shape|node_first_brick"),
        (lambda h: h.pop("brick_scale"), "unused bytes|bytes after the last tensor|missing"),
        (lambda h: h["tile_child"].update(extra=1), "exactly dtype, shape, data_offsets"),
        (lambda h: h["__metadata__"].update(resolution="17"), "not a multiple"),
        (lambda h: h["__metadata__"].update(resolution="1e999"), "integer|range"),
        (lambda h: h["__metadata__"].update(resolution=10**400), "must be a string"),
        (lambda h: h["__metadata__"].update(voxel_size="NaN"), "range"),
        (lambda h: h["__metadata__"].update(voxel_size="0.5"), "scale / resolution"),
        (lambda h: h["__metadata__"].update(origin="[1, 2]"), "list of 3 numbers"),
        (lambda h: h["__metadata__"].update(origin="[1, 2, 3]"), "uniform scale"),
        (lambda h: h["__metadata__"].update(bits="16"), "dtype uint8, expected uint16"),
        (lambda h: h["__metadata__"].update(bits="12"), "8 or 16"),
        (lambda h: h["__metadata__"].update(format_version="2"), "not supported"),
        (lambda h: h["__metadata__"].update(format="other"), "format"),
        (lambda h: h["__metadata__"].pop("data_sha256"), "missing data_sha256"),
        (lambda h: h["__metadata__"].update(data_sha256="00"), "64 lowercase hex"),
        (lambda h: h.pop("__metadata__"), "no __metadata__"),
    ],
)
def test_bad_header_fields(small_file, tmp_path, change, match):
    expect_error(tmp_path / "f.safetensors", mutate(small_file, change), match)


def _as_file(tensors):
    """Replace the decoded ``node_child`` by the file's encoding, in place, for editing."""
    tensors.update(tile.file_tensors(tensors))
    del tensors["node_child"]
    return tensors


def rewrite(small_file, path, edit):
    """A file whose tensors were edited and re-checksummed: only the structure checks can tell."""
    grid = load_grid(small_file)
    tensors = {k: np.array(v) for k, v in grid.tensors.items()}
    edit(tensors)
    meta = {k: v for k, v in split(small_file)[0]["__metadata__"].items()}
    tile.write_grid(path, tensors, meta)
    return path.read_bytes()


@pytest.mark.parametrize(
    "edit, match",
    [
        (
            lambda t: t["node_child"].reshape(-1).__setitem__(0, t["brick_data"].shape[0]),
            r"node_child has an index outside",
        ),
        (  # the file's encoding: a relative index past the node's 512 slots
            lambda t: _as_file(t)["node_child_rel"].reshape(-1).__setitem__(0, 600),
            r"impossible index",
        ),
        (lambda t: _as_file(t)["node_first_brick"].__setitem__(0, -5), r"impossible index"),
        (
            lambda t: t["tile_child"].reshape(-1).__setitem__(0, 99),
            r"tile_child has an index outside",
        ),
        (lambda t: t["node_coord"].__setitem__(0, [5, 0, 0]), "node_coord"),
        (
            lambda t: t["node_child"].__setitem__(
                np.nonzero(t["node_child"] < 0)[0][0:1], np.maximum(t["node_child"][0], 0)
            ),
            "exactly once",
        ),
        (lambda t: t["tile_value"].reshape(-1).__setitem__(0, np.nan), "NaN"),
        (lambda t: t["brick_scale"].__setitem__(0, -1.0), "negative"),
        (lambda t: t["brick_offset"].__setitem__(0, np.inf), "non-finite"),
    ],
)
def test_bad_tensor_contents(small_file, tmp_path, edit, match):
    path = tmp_path / "c.safetensors"
    blob = rewrite(small_file, path, edit)
    expect_error(path, blob, match)


def test_flipped_data_byte_fails_the_checksum(small_file, tmp_path):
    raw = bytearray(small_file.read_bytes())
    raw[-100] ^= 0x01  # a brick code: structurally fine
    path = tmp_path / "x.safetensors"
    expect_error(path, bytes(raw), "data_sha256")
    assert load_grid(path, verify=False).n_bricks > 0  # only the checksum could tell


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_fuzz_mutations_load_or_raise_grid_format_error(small_file, tmp_path_factory, data):
    raw = bytearray(small_file.read_bytes())
    header_end = 8 + int.from_bytes(raw[:8], "little")
    edits = data.draw(
        st.lists(
            st.tuples(
                st.one_of(st.integers(0, header_end + 16), st.integers(0, len(raw) - 1)),
                st.integers(0, 255),
            ),
            min_size=1,
            max_size=4,
        )
    )
    for position, byte in edits:
        raw[position] = byte
    if data.draw(st.booleans()):
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    path = tmp_path_factory.mktemp("fuzz") / "m.safetensors"
    path.write_bytes(bytes(raw))
    verify = data.draw(st.booleans())
    try:
        grid = load_grid(path, verify=verify)
    except GridFormatError:
        return
    # whatever loads is safe to query
    rng = np.random.default_rng(0)
    lo, hi = grid.bounds
    grid.sample(rng.uniform(lo - 0.1, hi + 0.1, (200, 3)))
    grid.to_dense()
    assert isinstance(grid, Grid)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_codes_in_range_is_the_dequantized_test(dtype):
    """The integer comparison of codes_in_range is the dequantized values' [lo, hi] test, with
    bricks of scale 0 and codes exactly on a bound."""
    from sdfbake.pipeline.grid import codes_in_range

    rng = np.random.default_rng(5)
    top = np.iinfo(dtype).max if np.issubdtype(dtype, np.integer) else 255
    codes = rng.integers(0, top + 1, size=(30, 9, 9, 9)).astype(dtype)
    offset = rng.normal(size=30) * 0.5
    scale = np.abs(rng.normal(size=30)) * 2.0 / top
    scale[:4] = 0.0
    offset[:4] = [-0.3, -0.05, 0.05, 0.3]
    offset[5] = -0.1 - scale[5] * 40  # code 40 lands exactly on lo = −0.1 (to rounding)
    v = offset[:, None, None, None] + scale[:, None, None, None] * codes.astype(np.float64)
    for lo, hi in ((-0.1, 0.1), (0.0, np.inf), (-np.inf, 0.2)):
        assert np.array_equal(codes_in_range(codes, offset, scale, lo, hi), (v >= lo) & (v <= hi)), (lo, hi)
