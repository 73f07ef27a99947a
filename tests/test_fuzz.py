"""The grid loader and the C++ ingestion treat every grid as untrusted.

Mutations of a small valid grid (N = 16) — truncation, byte flips in header and data, header
JSON edits of offsets, shapes, dtypes and metadata, tensor values — each with and without a
recomputed ``data_sha256``, so the structural checks are exercised past the checksum. A file
either loads (and then ``sample()`` works in Python and in C++) or raises
``GridFormatError``; nothing else. Tampered arrays handed to the C++ core directly
(``_core.sample`` / ``_core.render``) raise ``ValueError``, never crash. Hypothesis runs
derandomized: the same examples on every run.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_tile import sphere_sparse, world_matrix

from sdfbake.pipeline import tile
from sdfbake.pipeline.grid import GridFormatError, load_grid
from sdfbake.renderer import _core

FUZZ = settings(
    max_examples=1000,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
# the tensors as the file stores them (node_child is encoded as node_child_rel + node_first_brick)
TENSORS = ("tile_child", "tile_value", "node_coord", "node_child_rel", "node_first_brick",
           "node_value", "brick_data", "brick_offset", "brick_scale")  # fmt: skip
_counter = itertools.count()


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """(path, header dict, data bytes, tensors) of a valid N = 16 grid with a few bricks."""
    path = tmp_path_factory.mktemp("fuzz") / "small.safetensors"
    sparse = sphere_sparse(16, (0.5, 0.5, 0.5), 0.3, band_voxels=1.0)
    tensors, meta, _ = tile.quantize(sparse, 8, world_matrix(2.0, (-1.0, 0.5, 0.25)),
                                     source_sha256="0" * 64, source_name="ball.obj")
    tile.write_grid(path, tensors, meta)
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    return path, json.loads(raw[8 : 8 + n]), raw[8 + n :], {k: np.array(v) for k, v in tensors.items()}


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mutants")
    # a fresh name per example: a loaded Grid maps its file, so files are never rewritten
    return lambda: folder / f"m{next(_counter)}.safetensors"


def join(header: dict, data: bytes, rechecksum: bool) -> bytes:
    header = json.loads(json.dumps(header))
    meta = header.get("__metadata__")
    if rechecksum and isinstance(meta, dict):
        meta["data_sha256"] = hashlib.sha256(data).hexdigest()
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + data


def load_or_refuse(path, verify: bool = True):
    """The contract: a Grid whose queries work, or GridFormatError. Returns the grid or None."""
    try:
        grid = load_grid(path, verify=verify)
    except GridFormatError:
        return None
    rng = np.random.default_rng(1)
    lo, hi = grid.bounds
    pts = np.vstack([rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), (300, 3)),
                     [[np.inf, 0, 0], [-1e30, 1e30, 0], lo, hi]])
    assert grid.sample(np.vstack([pts, [[np.nan, 0, 0], [-1e300, 1e300, 0]]])).shape == (len(pts) + 2,)
    # what Python accepts the C++ core must accept too, and sample without crashing
    # (no NaN points here: see test_core_sample_nan_point_in_a_subprocess)
    values = _core.sample(grid.tensors, grid.resolution, grid.voxel_size, tuple(grid.origin), pts)
    assert values.shape == (len(pts),)
    return grid


def test_the_unmutated_grid_loads(small, scratch):
    path = scratch()
    path.write_bytes(join(small[1], small[2], rechecksum=False))
    assert load_or_refuse(path) is not None


# ---- raw bytes ------------------------------------------------------------------------------


@FUZZ
@given(data=st.data())
def test_truncation_and_byte_flips(small, scratch, data):
    _, header, body, _ = small
    raw = bytearray(join(header, body, rechecksum=False))
    header_end = 8 + int.from_bytes(raw[:8], "little")
    where = data.draw(st.sampled_from(["header", "data", "anywhere"]))
    lo, hi = {"header": (0, header_end - 1), "data": (header_end, len(raw) - 1),
              "anywhere": (0, len(raw) - 1)}[where]
    for _ in range(data.draw(st.integers(0, 6))):
        raw[data.draw(st.integers(lo, hi))] ^= 1 << data.draw(st.integers(0, 7))
    if where != "header" and data.draw(st.booleans()):
        # recompute the checksum over the flipped data: only the structure checks can tell
        try:
            head = json.loads(raw[8:header_end])
        except ValueError:  # a flip broke the header itself: keep the bytes as they are
            head = None
        if isinstance(head, dict):
            raw = bytearray(join(head, bytes(raw[header_end:]), rechecksum=True))
    if data.draw(st.booleans()):
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    path = scratch()
    path.write_bytes(bytes(raw))
    load_or_refuse(path, verify=data.draw(st.booleans()))


# ---- header JSON edits ------------------------------------------------------------------------

json_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**64), 2**64),
    st.sampled_from([0, 1, -1, 2**31 - 1, 2**31, 2**53 + 1, 2**62, 2**63]),
    st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=6),
)  # fmt: skip
json_values = st.recursive(json_scalars, lambda v: st.lists(v, max_size=5), max_leaves=12)
META_KEYS = ("resolution", "voxel_size", "origin", "world_from_canonical", "band_voxels", "bits",
             "quant_max_error_voxels", "format", "format_version", "data_sha256", "source_sha256")


def _meta_value(draw):
    kind = draw(st.sampled_from(["json", "number", "vector", "text"]))
    if kind == "json":
        return json.dumps(draw(json_values))
    if kind == "number":
        return draw(st.sampled_from(["0", "-8", "8", "16", "24", "65536", "65544", "1e999", "-0.0",
                                     "NaN", "Infinity", "1e-300", "0.125", "2.5", "true", "[16]"]))
    if kind == "vector":
        return json.dumps(draw(st.lists(st.sampled_from([0.0, 1.0, -1e300, 1e300, 0.5, 2.0]),
                                        min_size=0, max_size=17)))
    return draw(st.text(max_size=12))


@FUZZ
@given(data=st.data())
def test_header_json_edits(small, scratch, data):
    _, header, body, _ = small
    header = json.loads(json.dumps(header))
    for _ in range(data.draw(st.integers(1, 3))):
        target = data.draw(st.sampled_from([*TENSORS, "__metadata__", "extra_tensor"]))
        if target == "__metadata__":
            key = data.draw(st.sampled_from(META_KEYS))
            if data.draw(st.integers(0, 9)) == 0:
                header["__metadata__"].pop(key, None)
            else:
                header["__metadata__"][key] = _meta_value(data.draw)
        elif target == "extra_tensor":
            header["extra"] = {"dtype": "U8", "shape": [data.draw(st.integers(0, 64))],
                               "data_offsets": [len(body), len(body) + data.draw(st.integers(0, 64))]}
        else:
            entry = header[target]
            field = data.draw(st.sampled_from(["dtype", "shape", "data_offsets", "shape_dim", "offset_shift"]))
            if field == "dtype":
                entry["dtype"] = data.draw(st.sampled_from(["U8", "I8", "U16", "I16", "F16", "U32", "I32",
                                                            "F32", "U64", "I64", "F64", "BOOL", "Q7", "", 3]))
            elif field == "shape_dim" and isinstance(entry.get("shape"), list) and entry["shape"]:
                i = data.draw(st.integers(0, len(entry["shape"]) - 1))
                entry["shape"][i] = data.draw(st.sampled_from([0, 1, 2, 7, 9, 10**6, 2**31, 2**62, -1]))
            elif field == "offset_shift" and isinstance(entry.get("data_offsets"), list):
                shift = data.draw(st.sampled_from([-8, -4, -1, 1, 4, 8, 729, -729]))
                entry["data_offsets"] = [max(0, o + shift) if isinstance(o, int) and data.draw(st.booleans())
                                         else o for o in entry["data_offsets"]]
            elif field in ("dtype", "shape", "data_offsets"):
                entry[field] = data.draw(json_values)
    path = scratch()
    path.write_bytes(join(header, body, rechecksum=data.draw(st.booleans())))
    load_or_refuse(path, verify=data.draw(st.booleans()))


# ---- tensor values, re-checksummed ------------------------------------------------------------

INT_VALUES = [-(2**31), -5, -2, -1, 0, 1, 2, 3, 7, 8, 63, 64, 2**31 - 1]
FLOAT_VALUES = [np.nan, np.inf, -np.inf, -1.0, 0.0, -0.0, 1e-40, 1e38, 3.0, -3.0]


def _write_tensors(path, tensors, meta):
    tile.write_grid(path, tensors, meta)  # recomputes data_sha256
    return path


def _write_or_refuse(path, tensors, meta):
    """Write in-memory tensors; an edit the file encoding cannot even hold is refused by the
    writer (a node's bricks more than 512 apart) — that counts as refused too."""
    try:
        return _write_tensors(path, tensors, meta)
    except tile.TileInputError:
        return None


@FUZZ
@given(data=st.data())
def test_tensor_value_tampering(small, scratch, data):
    _, header, _, base = small
    tensors = {k: v.copy() for k, v in tile.file_tensors(base).items()}
    for _ in range(data.draw(st.integers(1, 4))):
        name = data.draw(st.sampled_from(TENSORS))
        flat = tensors[name].reshape(-1)
        if flat.size == 0:
            continue
        i = data.draw(st.integers(0, flat.size - 1))
        if flat.dtype.kind in "iu":
            info = np.iinfo(flat.dtype)
            flat[i] = int(np.clip(data.draw(st.sampled_from(INT_VALUES)), info.min, info.max))
        else:
            with np.errstate(over="ignore"):
                flat[i] = data.draw(st.sampled_from(FLOAT_VALUES))
    path = _write_tensors(scratch(), tensors, header["__metadata__"])
    load_or_refuse(path)


# ---- tampering that both the loader and the C++ ingestion must refuse ---------------------------


def _set(name, index, value):
    def edit(t):
        t[name].reshape(-1)[index] = value
    return edit


def _first_node_slot(kind):
    def edit(t):
        nc = t["node_child"].reshape(-1)
        i = int(np.flatnonzero(nc >= 0)[0] if kind == "stored" else np.flatnonzero(nc < 0)[0])
        if kind == "stored":
            nc[i] = t["brick_data"].shape[0]  # one past the last brick
        elif kind == "minus2":
            nc[i] = -2
        else:
            nc[i] = 2**31 - 1
    return edit


def _node_tile(t):
    return int(np.flatnonzero(t["tile_child"].reshape(-1) >= 0)[0])


REFUSED = {
    "node_child past n_bricks": (_first_node_slot("stored"), r"node_child"),
    "node_child = -2": (_first_node_slot("minus2"), r"node_child"),
    "node_child = INT_MAX": (_first_node_slot("max"), r"node_child"),
    "tile_child past n_nodes": (lambda t: t["tile_child"].reshape(-1).__setitem__(
        _node_tile(t), t["node_child"].shape[0]), r"tile_child"),
    "tile_child = -7": (lambda t: t["tile_child"].reshape(-1).__setitem__(_node_tile(t), -7), r"tile_child"),
    "tile_child = INT_MIN": (lambda t: t["tile_child"].reshape(-1).__setitem__(0, -(2**31)), r"tile_child"),
    "brick_offset one short": (lambda t: t.__setitem__("brick_offset", t["brick_offset"][:-1]),
                               r"brick_offset"),
    "brick_scale one long": (lambda t: t.__setitem__("brick_scale", np.append(t["brick_scale"], 1.0)
                                                     .astype(np.float32)), r"brick_scale"),
    "brick_data one short": (lambda t: t.__setitem__("brick_data", t["brick_data"][:-1]),
                             r"brick_(offset|scale)|node_child"),
    "node_value one node short": (lambda t: t.__setitem__("node_value", t["node_value"][:-1]), r"node_value"),
    "node_child one node long": (lambda t: t.__setitem__("node_child", np.concatenate(
        [t["node_child"], t["node_child"][:1]])), r"node_(child|value)"),
    "tile_child wrong shape": (lambda t: t.__setitem__("tile_child", np.zeros((2, 1, 1), np.int32)),
                               r"tile_child"),
    "NaN tile_value": (_set("tile_value", 0, np.nan), r"NaN"),
    "NaN node_value": (_set("node_value", 0, np.nan), r"NaN"),
    "Inf brick_offset": (_set("brick_offset", 0, np.inf), r"non-finite"),
    "NaN brick_scale": (_set("brick_scale", 0, np.nan), r"non-finite"),
    "negative brick_scale": (_set("brick_scale", 0, -1.0), r"negative"),
}


@pytest.mark.parametrize("case", list(REFUSED))
def test_tampered_values_refused_by_loader_and_core(small, scratch, case):
    _, header, _, base = small
    edit, match = REFUSED[case]
    tensors = {k: v.copy() for k, v in base.items()}
    edit(tensors)
    path = _write_or_refuse(scratch(), tensors, header["__metadata__"])
    # a far slot of −2 has no encoding in the file (0xFFFF is the only far code): nothing to refuse
    same_file = path is not None and tile.data_sha256(tensors) == tile.data_sha256(base)
    if path is not None and not same_file:
        with pytest.raises(GridFormatError):
            load_grid(path)
    meta = load_grid(small[0]).metadata
    args = (tensors, meta["resolution"], meta["voxel_size"], tuple(meta["origin"]))
    with pytest.raises(ValueError, match=match):
        _core.sample(*args, np.zeros((4, 3)))
    with pytest.raises(ValueError, match=match):
        _core.render(*args, eye=(3.0, 3.0, 3.0), target=(0.0, 0.0, 0.0), width=8, height=8, threads=1)


@pytest.mark.parametrize(
    "resolution, voxel_size, origin, match",
    [
        (0, None, None, r"resolution"),
        (-16, None, None, r"resolution"),
        (17, None, None, r"resolution"),
        (2**31 - 8, None, None, r"tile_child|resolution"),
        (1 << 20, None, None, r"tile_child|resolution"),
        (None, 0.0, None, r"voxel size"),
        (None, -0.125, None, r"voxel size"),
        (None, math.nan, None, r"voxel size"),
        (None, math.inf, None, r"voxel size"),
        (None, 1e-300, None, r"voxel size"),
        (None, 1e300, None, r"voxel size"),
        (None, None, (math.nan, 0.0, 0.0), r"origin"),
        (None, None, (0.0, -math.inf, 0.0), r"origin"),
        (None, None, (0.0, 0.0, 1e300), r"origin"),
    ],
)
def test_core_refuses_bad_scalars(small, resolution, voxel_size, origin, match):
    grid = load_grid(small[0])
    args = (
        grid.tensors,
        grid.resolution if resolution is None else resolution,
        grid.voxel_size if voxel_size is None else voxel_size,
        tuple(grid.origin) if origin is None else origin,
    )
    with pytest.raises(ValueError, match=match):
        _core.sample(*args, np.zeros((2, 3)))
    with pytest.raises(ValueError, match=match):
        _core.render(*args, eye=(3.0, 3.0, 3.0), target=(0.0, 0.0, 0.0), width=8, height=8, threads=1)


def test_core_lied_resolution_with_the_same_tiles_stays_in_bounds(small):
    """N = 24 has the one tile of N = 16: the arrays fit, so the core accepts the view and every
    lookup stays inside them (the lie shows only as a different field)."""
    grid = load_grid(small[0])
    pts = np.random.default_rng(2).uniform(-2, 4, (500, 3))
    out = _core.sample(grid.tensors, 24, grid.voxel_size, tuple(grid.origin), pts)
    assert out.shape == (500,)


def test_core_wrong_dtype_is_a_type_error(small):
    grid = load_grid(small[0])
    tensors = dict(grid.tensors)
    tensors["node_child"] = tensors["node_child"].astype(np.int64)
    with pytest.raises(TypeError, match="node_child"):
        _core.sample(tensors, grid.resolution, grid.voxel_size, tuple(grid.origin), np.zeros((1, 3)))
    tensors = dict(grid.tensors)
    tensors["brick_offset"] = np.repeat(tensors["brick_offset"], 2)[::2]  # strided view
    with pytest.raises(TypeError, match="C-contiguous"):
        _core.sample(tensors, grid.resolution, grid.voxel_size, tuple(grid.origin), np.zeros((1, 3)))


NAN_SCRIPT = """
import numpy as np
from sdfbake.pipeline.grid import load_grid
from sdfbake.renderer import _core
g = load_grid({path!r})
pts = np.zeros((2001, 3))
pts[:, 0] = np.nan
pts[:, 1:] = np.linspace(-1, 3, len(pts))[:, None]
out = _core.sample(g.tensors, g.resolution, g.voxel_size, tuple(g.origin), pts)
assert out.shape == (len(pts),)
assert np.isnan(out).all()  # a non-finite point has no distance
"""


def test_core_sample_nan_point_in_a_subprocess(small):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", NAN_SCRIPT.format(path=str(small[0]))],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, f"exit code {proc.returncode}: {proc.stderr[-2000:]}"
