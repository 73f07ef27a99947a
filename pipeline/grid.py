"""Open a baked grid file: ``load_grid(path) -> Grid`` (the loader training code imports).

The ``.safetensors`` file (docs/FORMAT.md) is treated as untrusted input: the header is parsed
with ``json`` alone (no pickle, no code), and every length, offset, dtype, shape, index and
metadata value is checked before an array is built; any problem raises
:class:`GridFormatError` naming the file and what was wrong. Arrays are read-only views over
one ``mmap`` of the file (zero copy; pages load on first touch), so opening a grid is cheap and
it can be shared by forked data-loader workers.

Units: points and distances are in world units; ``(x, y, z)`` order; samples at
``origin + voxel_size * (i, j, k)``, ``0 ≤ i, j, k ≤ N`` inclusive.
"""

from __future__ import annotations

import hashlib
import json
import math
import mmap
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_NAME = "sdfbake-grid"
SUPPORTED_VERSIONS = ("1",)
BRICK = 8
TILE = 8
BRICK_SAMPLES = BRICK + 1
MAX_HEADER_BYTES = 100_000_000  # the safetensors library's own limit
MAX_RESOLUTION = 1 << 16
DEFAULT_MAX_DENSE_SAMPLES = 1 << 27  # 512 MiB of float32

_DTYPES = {
    "BOOL": np.dtype("?"),
    "U8": np.dtype("<u1"),
    "I8": np.dtype("<i1"),
    "U16": np.dtype("<u2"),
    "I16": np.dtype("<i2"),
    "F16": np.dtype("<f2"),
    "U32": np.dtype("<u4"),
    "I32": np.dtype("<i4"),
    "F32": np.dtype("<f4"),
    "U64": np.dtype("<u8"),
    "I64": np.dtype("<i8"),
    "F64": np.dtype("<f8"),
}
REQUIRED_METADATA = (
    "format",
    "format_version",
    "resolution",
    "voxel_size",
    "origin",
    "world_from_canonical",
    "band_voxels",
    "bits",
    "quant_max_error_voxels",
    "quant_rms_error_voxels",
    "source_sha256",
    "source_name",
    "data_sha256",
    "created_by",
)
_HEX64 = re.compile(r"[0-9a-f]{64}")


class GridFormatError(ValueError):
    """A grid file that is not a valid sdfbake grid. ``str()`` reads ``<file>: <problem>``."""

    def __init__(self, path: object, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: not a valid sdfbake grid: {problem}")


def load_grid(path: str | Path, verify: bool = True) -> Grid:
    """Open ``path``: our ``.safetensors`` grid, or an OpenVDB ``.vdb`` level set.

    ``verify`` checks the ``data_sha256`` checksum of the tensor bytes (reads the whole file
    once); the structural checks always run.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".vdb":
        return _load_vdb(path)
    if suffix != ".safetensors":
        raise GridFormatError(
            path, f"unknown extension {path.suffix!r} (expected .safetensors or .vdb)"
        )
    return _load_safetensors(path, verify)


def _load_vdb(path: Path, bits: int = 16) -> Grid:
    """An OpenVDB level set (Houdini, Blender, ours) as a Grid, held in memory.

    The C++ reader lays the level set out in our bricks; its far field is
    ``±(background − √3/2·h)``, a lower bound on |d| beyond the narrow band. The samples are
    quantized to ``bits`` like a bake (16 by default: a VDB is half floats already).
    """
    from sdfbake.pipeline.atomic import sha256_file
    from sdfbake.pipeline.numerics import round_toward_zero
    from sdfbake.pipeline.sdf import SparseSdf
    from sdfbake.pipeline.tile import quantize
    from sdfbake.renderer.vdb import read_level_set

    try:
        ls = read_level_set(path)
    except (RuntimeError, ValueError) as exc:
        raise GridFormatError(path, str(exc).removeprefix(f"{path}: ")) from None
    n, h = int(ls["resolution"]), float(ls["voxel_size"])
    scale = n * h  # canonical unit cube → world
    world_from_canonical = np.eye(4)
    world_from_canonical[:3, :3] *= scale
    world_from_canonical[:3, 3] = np.asarray(ls["origin"], dtype=np.float64)
    n_bricks = int(ls["brick_values"].shape[0])
    sparse = SparseSdf(
        resolution=n,
        voxel_size=1.0 / n,
        # FORMAT.md: every far value exceeds the band; the VDB's far bound sets the band here
        band_voxels=float(ls["far_bound"]) / h * 0.999,
        tile_child=ls["tile_child"],
        tile_value=round_toward_zero(ls["tile_value"].astype(np.float64) / scale, np.float32),
        node_coord=ls["node_coord"],
        node_child=ls["node_child"],
        node_value=round_toward_zero(ls["node_value"].astype(np.float64) / scale, np.float32),
        brick_coord=brick_coords_of(ls["node_coord"], ls["node_child"], n_bricks).astype(np.int32),
        brick_values=(ls["brick_values"] / scale).astype(np.float32),
    )
    digest = sha256_file(path)
    tensors, metadata, _ = quantize(
        sparse, bits, world_from_canonical, source_sha256=digest, source_name=path.name
    )
    return Grid(path, _parse_metadata(path, metadata), tensors)


# ---- parsing ---------------------------------------------------------------------------------------


def _load_safetensors(path: Path, verify: bool) -> Grid:
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size < 8:
                raise GridFormatError(
                    path, f"file is {size} bytes, shorter than the 8-byte header length"
                )
            header_len = int.from_bytes(f.read(8), "little")
            if header_len < 2 or header_len > min(size - 8, MAX_HEADER_BYTES):
                raise GridFormatError(
                    path,
                    f"header length {header_len} does not fit in the file ({size} bytes)"
                    if header_len > size - 8
                    else f"header length {header_len} is out of range",
                )
            raw_header = f.read(header_len)
            buffer = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except OSError as exc:
        raise GridFormatError(path, f"cannot read the file: {exc.strerror or exc}") from None
    data_start = 8 + header_len
    header = _parse_header(path, raw_header)
    metadata = _parse_metadata(path, header.pop("__metadata__", None))
    tensors = _map_tensors(path, header, buffer, data_start, size - data_start)
    tensors = _decode_node_children(path, tensors)
    _check_structure(path, metadata, tensors)
    if verify:
        digest = hashlib.sha256(memoryview(buffer)[data_start:]).hexdigest()
        if digest != metadata["data_sha256"]:
            raise GridFormatError(
                path,
                "the tensor data do not match data_sha256 (the file is corrupt or was modified)",
            )
    return Grid(path, metadata, tensors)


def _parse_header(path: Path, raw: bytes) -> dict[str, Any]:
    def reject_constant(name: str) -> Any:
        raise ValueError(f"{name} is not allowed")

    def unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in pairs:
            if k in out:
                raise ValueError(f"duplicate key {k!r}")
            out[k] = v
        return out

    try:
        text = raw.decode("utf-8")
        header = json.loads(text, parse_constant=reject_constant, object_pairs_hook=unique_keys)
    except UnicodeDecodeError:
        raise GridFormatError(path, "the header is not UTF-8 text") from None
    except (ValueError, RecursionError) as exc:
        raise GridFormatError(path, f"the header is not valid JSON ({exc})") from None
    if not isinstance(header, dict):
        raise GridFormatError(
            path, f"the header must be a JSON object, got {type(header).__name__}"
        )
    return header


def _parse_metadata(path: Path, raw: Any) -> dict[str, Any]:
    """The ``__metadata__`` strings → typed values, each checked for type and range."""
    if not isinstance(raw, dict):
        raise GridFormatError(path, "the header has no __metadata__ object")
    for k, v in raw.items():
        if not isinstance(v, str):
            raise GridFormatError(path, f"metadata {k!r} must be a string, got {type(v).__name__}")
    missing = [k for k in REQUIRED_METADATA if k not in raw]
    if missing:
        raise GridFormatError(path, f"metadata is missing {', '.join(missing)}")
    if raw["format"] != FORMAT_NAME:
        raise GridFormatError(
            path, f"metadata format is {raw['format']!r}, expected {FORMAT_NAME!r}"
        )
    if raw["format_version"] not in SUPPORTED_VERSIONS:
        raise GridFormatError(
            path,
            f"format_version {raw['format_version']!r} is not supported by this reader "
            f"(supports {', '.join(SUPPORTED_VERSIONS)}); upgrade sdfbake",
        )

    def number(key: str, lo: float = -math.inf, hi: float = math.inf, integer: bool = False) -> Any:
        value = _json_value(path, key, raw[key])
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or (integer and not isinstance(value, int))
        ):
            raise GridFormatError(
                path, f"metadata {key!r} must be {'an integer' if integer else 'a number'}"
            )
        if not ((isinstance(value, int) or math.isfinite(value)) and lo <= value <= hi):
            raise GridFormatError(path, f"metadata {key!r} = {value} is out of range [{lo}, {hi}]")
        return value

    def vector(key: str, shape: tuple[int, ...]) -> np.ndarray:
        value = _json_value(path, key, raw[key])
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            arr = None
        if arr is None or arr.size != math.prod(shape) or arr.ndim not in (1, len(shape)):
            raise GridFormatError(
                path, f"metadata {key!r} must be a list of {math.prod(shape)} numbers"
            )
        arr = arr.reshape(shape)
        if not np.isfinite(arr).all():
            raise GridFormatError(path, f"metadata {key!r} has non-finite entries")
        return arr

    meta: dict[str, Any] = {k: v for k, v in raw.items()}
    n = number("resolution", BRICK, MAX_RESOLUTION, integer=True)
    if n % BRICK:
        raise GridFormatError(path, f"resolution {n} is not a multiple of {BRICK}")
    meta["resolution"] = n
    meta["voxel_size"] = float(number("voxel_size", 0.0))
    if meta["voxel_size"] <= 0:
        raise GridFormatError(path, "metadata 'voxel_size' must be > 0")
    meta["origin"] = vector("origin", (3,))
    meta["world_from_canonical"] = vector("world_from_canonical", (4, 4))
    meta["band_voxels"] = float(number("band_voxels", 0.0))
    meta["bits"] = number("bits", integer=True)
    if meta["bits"] not in (8, 16):
        raise GridFormatError(path, f"metadata 'bits' must be 8 or 16, got {meta['bits']}")
    for key in ("quant_max_error_voxels", "quant_rms_error_voxels"):
        meta[key] = float(number(key, 0.0))
    for key in ("surface_shift_max_voxels", "edge_crossing_shift_max_voxels"):
        if key in raw:
            meta[key] = float(number(key, 0.0))
    if not _HEX64.fullmatch(raw["data_sha256"]):
        raise GridFormatError(path, "metadata 'data_sha256' is not 64 lowercase hex digits")
    if raw["source_sha256"] and not _HEX64.fullmatch(raw["source_sha256"]):
        raise GridFormatError(path, "metadata 'source_sha256' is not 64 lowercase hex digits")
    # the frame and the sample lattice must agree: h = s / N, origin = translation
    m = meta["world_from_canonical"]
    s = float(m[0, 0])
    expected = np.zeros((4, 4))
    expected[:3, :3] = s * np.eye(3)
    expected[:3, 3] = meta["origin"]
    expected[3, 3] = 1.0
    tol = 1e-9 * max(1.0, float(np.abs(m).max()))
    if not s > 0 or np.abs(m - expected).max() > tol:
        raise GridFormatError(
            path, "world_from_canonical is not diag(s) + origin (uniform scale + translation)"
        )
    if not math.isclose(meta["voxel_size"], s / n, rel_tol=1e-9):
        raise GridFormatError(
            path, f"voxel_size {meta['voxel_size']} is not scale / resolution = {s / n}"
        )
    return meta


def _json_value(path: Path, key: str, text: str) -> Any:
    try:
        return json.loads(text, parse_constant=lambda c: math.nan)
    except (ValueError, RecursionError):
        raise GridFormatError(
            path, f"metadata {key!r} = {text[:40]!r} is not a JSON value"
        ) from None


def _map_tensors(
    path: Path, header: dict[str, Any], buffer: mmap.mmap, data_start: int, data_len: int
) -> dict[str, np.ndarray]:
    """Header entries → read-only arrays over the mmap, after checking every field."""
    spans = []
    for name, info in header.items():
        if not isinstance(info, dict) or set(info) != {"dtype", "shape", "data_offsets"}:
            raise GridFormatError(
                path, f"tensor {name!r}: entry must have exactly dtype, shape, data_offsets"
            )
        dtype = _DTYPES.get(info["dtype"]) if isinstance(info["dtype"], str) else None
        if dtype is None:
            raise GridFormatError(path, f"tensor {name!r}: unknown dtype {info['dtype']!r}")
        shape, offsets = info["shape"], info["data_offsets"]
        if not isinstance(shape, list) or not all(_is_count(d) for d in shape):
            raise GridFormatError(
                path, f"tensor {name!r}: shape must be a list of non-negative integers"
            )
        if (
            not isinstance(offsets, list)
            or len(offsets) != 2
            or not all(_is_count(o) for o in offsets)
        ):
            raise GridFormatError(
                path, f"tensor {name!r}: data_offsets must be [begin, end] integers"
            )
        begin, end = offsets
        if not begin <= end <= data_len:
            raise GridFormatError(
                path,
                f"tensor {name!r}: data_offsets [{begin}, {end}] outside the data section "
                f"({data_len} bytes; the file may be truncated)",
            )
        if end - begin != math.prod(shape) * dtype.itemsize:
            raise GridFormatError(
                path,
                f"tensor {name!r}: {end - begin} bytes for shape {shape} of {info['dtype']} "
                f"(needs {math.prod(shape) * dtype.itemsize})",
            )
        spans.append((begin, end, name, dtype, tuple(shape)))
    spans.sort()
    position = 0
    for begin, end, name, _, _ in spans:
        if begin < position:
            raise GridFormatError(path, f"tensor {name!r} overlaps the tensor before it")
        if begin > position:
            raise GridFormatError(
                path, f"unused bytes before tensor {name!r} (offset {position}..{begin})"
            )
        position = end
    if position != data_len:
        raise GridFormatError(
            path, f"{data_len - position} bytes after the last tensor are not described"
        )
    tensors = {}
    for begin, end, name, dtype, shape in spans:
        count = (end - begin) // dtype.itemsize
        arr = np.frombuffer(buffer, dtype=dtype, count=count, offset=data_start + begin)
        tensors[name] = arr.reshape(shape)
    return tensors


def _is_count(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and 0 <= x < 1 << 62


def _decode_node_children(path: Path, tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The file's ``node_child_rel`` (uint16, 0xFFFF far) + ``node_first_brick`` (int32) →
    ``node_child`` (n, 8, 8, 8) int32 brick indices (−1 far), what every reader uses."""
    rel, first = tensors.get("node_child_rel"), tensors.get("node_first_brick")
    if rel is None or first is None:
        missing = "node_child_rel" if rel is None else "node_first_brick"
        raise GridFormatError(path, f"tensor {missing!r} is missing")
    if rel.dtype != np.dtype("<u2") or rel.ndim != 4 or rel.shape[1:] != (TILE, TILE, TILE):
        raise GridFormatError(path, f"tensor 'node_child_rel' has dtype {rel.dtype} and shape "
                                    f"{rel.shape}, expected uint16 (n, 8, 8, 8)")
    if first.dtype != np.dtype("<i4") or first.shape != (rel.shape[0],):
        raise GridFormatError(path, f"tensor 'node_first_brick' has dtype {first.dtype} and "
                                    f"shape {first.shape}, expected int32 ({rel.shape[0]},)")
    stored = rel != 0xFFFF
    if (rel[stored] >= TILE**3).any() or (first < 0).any():
        raise GridFormatError(path, "node_child_rel / node_first_brick hold an impossible index")
    absolute = np.where(stored, first.astype(np.int64)[:, None, None, None] + rel, -1)
    if absolute.size and absolute.max() >= np.iinfo(np.int32).max:
        raise GridFormatError(path, "node_first_brick holds an impossible index")
    out = {k: v for k, v in tensors.items() if k not in ("node_child_rel", "node_first_brick")}
    node_child = absolute.astype(np.int32)
    node_child.flags.writeable = False  # like the mmap'd tensors: the Grid's arrays never change
    out["node_child"] = node_child
    return out


def _check_structure(path: Path, meta: dict[str, Any], tensors: dict[str, np.ndarray]) -> None:
    """Required tensors, their mutual shapes, index ranges and the node ↔ tile bijection."""
    n = meta["resolution"]
    blocks = n // BRICK
    t = -(-blocks // TILE)
    code = np.dtype("<u1") if meta["bits"] == 8 else np.dtype("<u2")

    def need(name: str, dtype: np.dtype, shape: tuple[int | None, ...]) -> np.ndarray:
        arr = tensors.get(name)
        if arr is None:
            raise GridFormatError(path, f"tensor {name!r} is missing")
        if arr.dtype != dtype:
            raise GridFormatError(path, f"tensor {name!r} has dtype {arr.dtype}, expected {dtype}")
        if len(arr.shape) != len(shape) or any(
            w is not None and w != a for a, w in zip(arr.shape, shape)
        ):
            want = tuple("n" if w is None else w for w in shape)
            raise GridFormatError(path, f"tensor {name!r} has shape {arr.shape}, expected {want}")
        return arr

    tile_child = need("tile_child", np.dtype("<i4"), (t, t, t))
    tile_value = need("tile_value", np.dtype("<f4"), (t, t, t))
    node_coord = need("node_coord", np.dtype("<i4"), (None, 3))
    n_nodes = node_coord.shape[0]
    node_child = need("node_child", np.dtype("<i4"), (n_nodes, TILE, TILE, TILE))
    node_value = need("node_value", np.dtype("<f2"), (n_nodes, TILE, TILE, TILE))
    brick_data = need("brick_data", code, (None, BRICK_SAMPLES, BRICK_SAMPLES, BRICK_SAMPLES))
    n_bricks = brick_data.shape[0]
    brick_offset = need("brick_offset", np.dtype("<f4"), (n_bricks,))
    brick_scale = need("brick_scale", np.dtype("<f4"), (n_bricks,))

    if tile_child.size and (tile_child.min() < -1 or tile_child.max() >= n_nodes):
        raise GridFormatError(path, f"tile_child has an index outside [-1, {n_nodes})")
    if int((tile_child >= 0).sum()) != n_nodes:
        raise GridFormatError(
            path, f"{int((tile_child >= 0).sum())} node tiles for {n_nodes} nodes"
        )
    if n_nodes:
        if node_coord.min() < 0 or node_coord.max() >= t:
            raise GridFormatError(path, f"node_coord has a tile coordinate outside [0, {t})")
        owner = tile_child[node_coord[:, 0], node_coord[:, 1], node_coord[:, 2]]
        if not np.array_equal(owner, np.arange(n_nodes)):
            raise GridFormatError(
                path, "node_coord and tile_child disagree (a node is not its tile's child)"
            )
        if node_child.min() < -1 or node_child.max() >= n_bricks:
            raise GridFormatError(path, f"node_child has an index outside [-1, {n_bricks})")
    stored = node_child[node_child >= 0]
    if stored.size != n_bricks or (n_bricks and np.bincount(stored, minlength=n_bricks).max() != 1):
        raise GridFormatError(path, "node_child must reference every brick exactly once")
    if n_bricks:
        coords = brick_coords_of(node_coord, node_child, n_bricks)
        if coords.max() >= blocks:
            raise GridFormatError(
                path, f"a stored brick lies outside the {blocks}³ bricks of the domain"
            )
    if np.isnan(tile_value).any() or np.isnan(node_value).any():
        raise GridFormatError(path, "far-field values contain NaN")
    if not (np.isfinite(brick_offset).all() and np.isfinite(brick_scale).all()):
        raise GridFormatError(path, "brick_offset / brick_scale contain non-finite values")
    if (brick_scale < 0).any():
        raise GridFormatError(path, "brick_scale has negative entries")


def band_voxels(grid: Any, default: float = 3.0) -> float:
    """The half-width of the band where a grid's values are distances (``band_voxels`` of its
    metadata, a number or its JSON text), voxels; ``default`` for a grid-like without one."""
    v = (getattr(grid, "metadata", None) or {}).get("band_voxels", default)
    v = float(json.loads(v) if isinstance(v, str) else v)
    return v if v > 0 else default


def codes_in_range(codes: np.ndarray, offset: np.ndarray, scale: np.ndarray, lo: float,
                   hi: float) -> np.ndarray:
    """Bool mask of ``codes`` (b, ...): which samples of each of the b bricks dequantize
    (``offset + scale · code``, world units) into [lo, hi]. Integer codes are compared as
    integers against each brick's bounds ⌈(lo − offset) / scale⌉ and ⌊(hi − offset) / scale⌋
    (no float copy of the bricks); a brick of scale 0 is ``lo ≤ offset ≤ hi`` throughout."""
    offset = np.asarray(offset, np.float64)
    scale = np.asarray(scale, np.float64)
    per_brick = (len(offset),) + (1,) * (codes.ndim - 1)
    if not np.issubdtype(codes.dtype, np.integer):
        v = offset.reshape(per_brick) + scale.reshape(per_brick) * codes
        return (v >= lo) & (v <= hi)
    info = np.iinfo(codes.dtype)
    with np.errstate(divide="ignore", invalid="ignore"):
        safe = np.where(scale > 0, scale, 1.0)
        first, last = np.ceil((lo - offset) / safe), np.floor((hi - offset) / safe)
    constant_in = (lo <= offset) & (offset <= hi)
    first = np.where(scale > 0, first, np.where(constant_in, info.min, info.max + 1))
    last = np.where(scale > 0, last, np.where(constant_in, info.max, info.min - 1))
    wide = np.int64 if info.bits >= 32 else np.int32
    first = np.clip(first, info.min - 1, info.max + 1).astype(wide).reshape(per_brick)
    last = np.clip(last, info.min - 1, info.max + 1).astype(wide).reshape(per_brick)
    if info.bits >= 32:
        codes = codes.astype(wide, copy=False)
    return (codes >= first) & (codes <= last)


def brick_coords_of(node_coord: np.ndarray, node_child: np.ndarray, n_bricks: int) -> np.ndarray:
    """(n_bricks, 3) int64 brick coordinates (x, y, z), from the node each brick hangs under."""
    node, lx, ly, lz = np.nonzero(node_child >= 0)
    index = node_child[node, lx, ly, lz]
    coords = np.empty((n_bricks, 3), dtype=np.int64)
    coords[index] = node_coord[node].astype(np.int64) * TILE + np.stack([lx, ly, lz], axis=1)
    return coords


# ---- the grid --------------------------------------------------------------------------------------


class Grid:
    """A loaded grid: metadata, the raw (memory-mapped, read-only) tensors, and queries.

    ``sample`` and ``to_dense`` give the dequantized field in world units: trilinear inside
    stored bricks, the conservative far-field bound elsewhere (``|v| ≤ |d|``, sign of ``d``).
    A lattice sample on the boundary between two bricks belongs to the brick on its upper side
    (the last brick on an axis owns sample ``N``), in ``sample`` and ``to_dense`` alike.
    """

    def __init__(self, path: Path, metadata: dict[str, Any], tensors: dict[str, np.ndarray]):
        self.path = path
        self.metadata = metadata
        self.tensors = tensors
        self._coords: np.ndarray | None = None

    # -- metadata ---------------------------------------------------------------------------------
    @property
    def resolution(self) -> int:
        return int(self.metadata["resolution"])

    @property
    def voxel_size(self) -> float:
        return float(self.metadata["voxel_size"])

    @property
    def origin(self) -> np.ndarray:
        """(3,) float64 world position of sample (0, 0, 0)."""
        return np.array(self.metadata["origin"], dtype=np.float64)

    @property
    def bits(self) -> int:
        return int(self.metadata["bits"])

    @property
    def world_from_canonical(self) -> np.ndarray:
        return np.array(self.metadata["world_from_canonical"], dtype=np.float64)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space (min, max) corners of the domain ``[origin, origin + N·h]``."""
        return self.origin, self.origin + self.resolution * self.voxel_size

    @property
    def n_bricks(self) -> int:
        return int(self.tensors["brick_data"].shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.tensors["node_coord"].shape[0])

    @property
    def brick_coords(self) -> np.ndarray:
        """(n_bricks, 3) int64: brick ``b`` covers samples ``8 * brick_coords[b] + 0 … 8``."""
        if self._coords is None:
            t = self.tensors
            self._coords = brick_coords_of(t["node_coord"], t["node_child"], self.n_bricks)
            self._coords.setflags(write=False)
        return self._coords

    def bricks(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield ``(brick_coord (3,), dequantized samples (9, 9, 9) float64)`` per stored brick."""
        for b, coord in enumerate(self.brick_coords):
            yield coord, self._dequantize(b)

    def _dequantize(self, b: int | np.ndarray) -> np.ndarray:
        t = self.tensors
        return t["brick_offset"][b].astype(np.float64) + t["brick_scale"][b].astype(np.float64) * t[
            "brick_data"
        ][b].astype(np.float64)

    # -- queries ------------------------------------------------------------------------------------
    def _locate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """World points → (inside mask, voxel coords u, owning brick coords, brick index or -1)."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must be an (n, 3) array, got shape {p.shape}")
        n = self.resolution
        u = (p - self.origin) / self.voxel_size
        inside = np.all((u >= 0) & (u <= n), axis=1)
        u = np.where(inside[:, None], u, 0.0)
        brick = np.minimum(np.floor(u / BRICK).astype(np.int64), n // BRICK - 1)
        tile = brick // TILE
        node = self.tensors["tile_child"][tile[:, 0], tile[:, 1], tile[:, 2]].astype(np.int64)
        local = brick % TILE
        index = np.full(len(p), -1, dtype=np.int64)
        has_node = node >= 0
        ln = local[has_node]
        index[has_node] = self.tensors["node_child"][node[has_node], ln[:, 0], ln[:, 1], ln[:, 2]]
        return inside, u, brick, index

    def _far_value(self, brick: np.ndarray) -> np.ndarray:
        """Far-field bound (float64) of the regions owning ``brick`` coords (0 in stored bricks)."""
        tile = brick // TILE
        node = self.tensors["tile_child"][tile[:, 0], tile[:, 1], tile[:, 2]].astype(np.int64)
        out = self.tensors["tile_value"][tile[:, 0], tile[:, 1], tile[:, 2]].astype(np.float64)
        has_node = node >= 0
        local = brick[has_node] % TILE
        out[has_node] = self.tensors["node_value"][
            node[has_node], local[:, 0], local[:, 1], local[:, 2]
        ].astype(np.float64)
        return out

    def sample(self, points: np.ndarray, outside: float = np.nan) -> np.ndarray:
        """Signed distance at (n, 3) world ``points`` → (n,) float64 world units.

        Trilinear in the dequantized samples of stored bricks; elsewhere the far-field value
        (a conservative bound, not the distance); ``outside`` beyond the domain.
        """
        inside, u, brick, index = self._locate(points)
        out = np.full(len(u), outside, dtype=np.float64)
        far = inside & (index < 0)
        out[far] = self._far_value(brick[far])
        near = inside & (index >= 0)
        if near.any():
            values, _ = self._trilinear(u[near], brick[near], index[near], gradient=False)
            out[near] = values
        return out

    def gradient(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) world-space gradient of the trilinear field in stored bricks; NaN elsewhere."""
        inside, u, brick, index = self._locate(points)
        out = np.full((len(u), 3), np.nan)
        near = inside & (index >= 0)
        if near.any():
            _, grad = self._trilinear(u[near], brick[near], index[near], gradient=True)
            out[near] = grad / self.voxel_size
        return out

    def _trilinear(
        self, u: np.ndarray, brick: np.ndarray, index: np.ndarray, gradient: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        f = u - BRICK * brick  # in [0, 8]
        cell = np.minimum(np.floor(f).astype(np.int64), BRICK - 1)
        w = f - cell
        data = self.tensors["brick_data"]
        off = self.tensors["brick_offset"][index].astype(np.float64)
        scl = self.tensors["brick_scale"][index].astype(np.float64)
        corner = np.empty((len(u), 2, 2, 2))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    q = data[index, cell[:, 0] + dx, cell[:, 1] + dy, cell[:, 2] + dz]
                    corner[:, dx, dy, dz] = off + scl * q.astype(np.float64)
        wx, wy, wz = w[:, 0, None, None], w[:, 1, None], w[:, 2]
        cx = corner[:, 0] * (1 - wx) + corner[:, 1] * wx  # (m, 2, 2) over (y, z)
        cy = cx[:, 0] * (1 - wy) + cx[:, 1] * wy  # (m, 2) over z
        value = cy[:, 0] * (1 - wz) + cy[:, 1] * wz
        if not gradient:
            return value, None
        dz = cy[:, 1] - cy[:, 0]
        dcy = cx[:, 1] - cx[:, 0]
        dy = dcy[:, 0] * (1 - wz) + dcy[:, 1] * wz
        dcx = corner[:, 1] - corner[:, 0]
        dcx_y = dcx[:, 0] * (1 - wy) + dcx[:, 1] * wy
        dx = dcx_y[:, 0] * (1 - wz) + dcx_y[:, 1] * wz
        return value, np.stack([dx, dy, dz], axis=1)

    def to_dense(self, max_cells: int = DEFAULT_MAX_DENSE_SAMPLES) -> np.ndarray:
        """All ``(N+1)³`` samples as float32 world distances, far regions at their bound.

        Equals ``sample()`` at the lattice points (cast to float32). Refused when ``(N+1)³``
        exceeds ``max_cells``: a dense grid is only for small files and debugging.
        """
        n = self.resolution
        count = (n + 1) ** 3
        if count > max_cells:
            raise ValueError(
                f"{self.path}: a dense {n + 1}³ grid is {count} samples ({count * 4 / 2**20:.0f} MiB), "
                f"over max_cells={max_cells}; use sample() on the points you need, or pass a "
                "larger max_cells"
            )
        blocks = n // BRICK
        owner = np.minimum(np.arange(n + 1) // BRICK, blocks - 1)
        # far value of every brick (0 where stored), then each sample takes its owner brick's
        grid_b = np.stack(np.meshgrid(*[np.arange(blocks)] * 3, indexing="ij"), axis=-1).reshape(
            -1, 3
        )
        far = self._far_value(grid_b).astype(np.float32).reshape(blocks, blocks, blocks)
        dense = far[np.ix_(owner, owner, owner)]
        for b, (bx, by, bz) in enumerate(self.brick_coords):
            ex, ey, ez = (int(c == blocks - 1) for c in (bx, by, bz))
            values = self._dequantize(b).astype(np.float32)
            dense[
                BRICK * bx : BRICK * bx + BRICK + ex,
                BRICK * by : BRICK * by + BRICK + ey,
                BRICK * bz : BRICK * bz + BRICK + ez,
            ] = values[: BRICK + ex, : BRICK + ey, : BRICK + ez]
        return dense

    def __repr__(self) -> str:
        lo, hi = self.bounds
        return (
            f"Grid({str(self.path)!r}, resolution={self.resolution}, voxel_size={self.voxel_size:.6g}, "
            f"bits={self.bits}, bricks={self.n_bricks}, nodes={self.n_nodes}, "
            f"bounds=[{', '.join(f'{v:.4g}' for v in lo)}] .. [{', '.join(f'{v:.4g}' for v in hi)}])"
        )


def _baked_domain(grid: Grid) -> tuple[int, np.ndarray, np.ndarray, float] | None:
    """For a ``.vdb`` that sdfbake wrote: the baked (resolution, lo, hi, band voxels) its
    metadata records. The reader lays a VDB out on the lattice its active voxels need (padded,
    another origin), and its band is the far bound below the background; the numbers a user
    compares with the ``.safetensors`` grid are the recorded ones."""
    if grid.path.suffix.lower() != ".vdb":
        return None
    from sdfbake.renderer.vdb import inspect_vdb

    try:
        m = inspect_vdb(grid.path)["metadata"]
        if m.get("format") != "sdfbake-grid":
            return None
        n = int(m["resolution"])
        origin = np.array(json.loads(m["origin"]), dtype=np.float64)
        h = float(m["voxel_size"])
        return n, origin, origin + n * h, float(m["band_voxels"])
    except (KeyError, ValueError, TypeError, RuntimeError):
        return None


def info_text(grid: Grid) -> str:
    """The text of ``sdfbake info FILE``: geometry, storage and errors of a grid."""
    n = grid.resolution
    lo, hi = grid.bounds
    size = grid.path.stat().st_size
    stored = grid.n_bricks * BRICK**3
    meta = dict(grid.metadata)
    baked = _baked_domain(grid)
    if baked is not None:
        n, lo, hi, meta["band_voxels"] = baked

    def vec(v: Any) -> str:
        return "(" + ", ".join(f"{x:.6g}" for x in v) + ")"

    n_blocks = (n // BRICK) ** 3
    lines = [
        f"file            {grid.path}",
        f"format          {meta['format']} v{meta['format_version']} ({meta['created_by']})",
        f"resolution      {n}³ cells, {n + 1}³ samples",
        f"voxel size      {grid.voxel_size:.6g} (world units)",
        f"world bounds    {vec(lo)} .. {vec(hi)}",
        (
            f"bricks          {grid.n_bricks} stored of {n_blocks} "
            f"({100.0 * grid.n_bricks / n_blocks:.2f}%), band ±{meta['band_voxels']:g} voxels"
        ),
        f"nodes           {grid.n_nodes}",
        f"bytes           {size} ({size / 2**20:.2f} MiB)",
        (
            f"bytes/voxel     {size / float(n) ** 3:.4g} per dense voxel, "
            f"{size / max(1, stored):.4g} per stored-brick voxel"
        ),
        f"bits            {grid.bits}",
        (
            f"quant error     max {meta['quant_max_error_voxels']:.4g}, "
            f"rms {meta['quant_rms_error_voxels']:.4g} voxels"
        ),
    ]
    if "surface_shift_max_voxels" in meta:
        shift = f"surface shift   max {meta['surface_shift_max_voxels']:.4g} voxels"
        if "edge_crossing_shift_max_voxels" in meta:
            shift += f" (along edges {meta['edge_crossing_shift_max_voxels']:.4g})"
        lines.append(shift)
    lines.append(
        f"source          {meta['source_name'] or '?'} sha256 {meta['source_sha256'] or '?'}"
    )
    return "\n".join(lines)
