"""Stage 3: quantize & tile the exact sparse SDF into the grid file (docs/FORMAT.md).

Pure core: :func:`quantize` turns a ``SparseSdf`` (canonical units, exact float32 samples) into
the file's tensors (world units, quantized bricks) plus its metadata and a :class:`TileReport`
of *measured* errors. :func:`write_grid` lays the tensors out as a deterministic safetensors
file; :func:`tile_file` is the adapter the workflow calls.

Units: everything in the output is in world units (the source mesh's), ``h = s / N`` where
``s`` is the uniform scale of ``world_from_canonical``. Errors are reported in voxels (``/ h``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sdfbake.pipeline.atomic import atomic_path, sha256_file
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.numerics import round_toward_zero

FORMAT_NAME = "sdfbake-grid"
FORMAT_VERSION = 1
BRICK = 8  # cells per brick edge
TILE = 8  # bricks per tile edge
BRICK_SAMPLES = BRICK + 1  # corner samples per brick edge (one-sample apron)

# numpy dtype name → safetensors dtype tag (the subset this format writes).
SAFETENSORS_DTYPES = {
    "uint8": "U8",
    "uint16": "U16",
    "int32": "I32",
    "float16": "F16",
    "float32": "F32",
}



class TileInputError(ValueError):
    """A ``SparseSdf`` or transform that cannot be tiled (wrong shapes, non-finite samples, ...)."""


@dataclass(frozen=True)
class TileReport:
    """What quantization did, measured by dequantizing and comparing with the exact samples.

    All errors are in voxels of the output grid. The *surface shift* is measured on every cell
    edge whose exact end values change sign: the linear zero crossing before vs after
    quantization.

    - ``surface_shift_max_voxels``: how far the crossing moved *along the surface normal*
      (``|Δt| · |d1 − d0| / h``: for a distance field the slope along the edge is the normal's
      component). This is the surface displacement, and it is what the 0.1-voxel budget bounds.
    - ``edge_crossing_shift_max_voxels``: how far the crossing moved *along the edge*, over the
      edges at most 60° from the normal (``|d1 − d0| ≥ h/2``). Every surface point has such an
      edge (the axis closest to its normal is within 54.7°).
    - ``edge_crossing_shift_max_all_voxels``: the same over all sign-change edges. On an edge
      almost tangent to the surface both end values are ≈ 0 and the crossing position is
      ill-conditioned (any error moves it by up to a whole edge); informational only.
    """

    bits: int
    n_bricks: int
    n_samples: int
    quant_max_error_voxels: float
    quant_rms_error_voxels: float
    surface_shift_max_voxels: float
    edge_crossing_shift_max_voxels: float
    edge_crossing_shift_max_all_voxels: float
    sign_change_edges: int
    # samples whose rounded code had the wrong sign and were moved one code toward their side
    sign_fixes: int
    # samples whose sign would still differ after dequantization (always 0: the core guarantees it)
    sign_errors: int
    flat_bricks: int

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ---- the pure core -------------------------------------------------------------------------------


def quantize(
    sparse: Any,
    bits: int,
    world_from_canonical: np.ndarray,
    *,
    source_sha256: str = "",
    source_name: str = "",
) -> tuple[dict[str, np.ndarray], dict[str, str], TileReport]:
    """Quantize a ``SparseSdf`` into the grid file's tensors and metadata (world units).

    Parameters
    ----------
    sparse : SparseSdf
        Canonical units: ``brick_values`` (nb, 9, 9, 9) float32 exact signed distances,
        ``tile_value``/``node_value`` conservative far-field bounds, ``voxel_size = 1/N``.
    bits : int
        8 or 16: bits per sample code; each brick maps its codes ``0 … 2^bits − 1`` affinely
        onto a range that covers ``[min, max]`` of its samples.
    world_from_canonical : (4, 4) float64
        Uniform scale ``s`` plus translation (``world = s * canonical + t``).

    Returns
    -------
    tensors : dict name → array, exactly the tensors of docs/FORMAT.md.
    metadata : dict name → str, the ``__metadata__`` block (``data_sha256`` included).
    report : TileReport with the measured quantization error and surface shift.

    Every dequantized sample keeps the sign of its exact value (``d < 0`` ⇔ ``d' < 0``), so
    the stored inside/outside classification is exact; far-field values are rounded toward
    zero, so they stay conservative bounds.
    """
    if bits not in (8, 16):
        raise TileInputError(f"bits must be 8 or 16, got {bits!r}")
    scale, translation = _split_transform(world_from_canonical)
    resolution = _check_sparse(sparse)
    h_canonical = float(sparse.voxel_size)
    voxel_size = scale * h_canonical  # world units

    values = np.asarray(sparse.brick_values)
    n_bricks = values.shape[0]
    codes, offsets, scales, st = quantize_bricks(values.reshape(n_bricks, -1), bits, scale, voxel_size)
    codes = codes.reshape(n_bricks, BRICK_SAMPLES, BRICK_SAMPLES, BRICK_SAMPLES)
    report = TileReport(
        bits=bits,
        n_bricks=n_bricks,
        n_samples=int(st["samples"]),
        quant_max_error_voxels=float(st["max_err"]),
        quant_rms_error_voxels=math.sqrt(st["sum_sq"] / st["samples"]) if st["samples"] else 0.0,
        surface_shift_max_voxels=float(st["shift_normal"]),
        edge_crossing_shift_max_voxels=float(st["shift_edge"]),
        edge_crossing_shift_max_all_voxels=float(st["shift_edge_all"]),
        sign_change_edges=int(st["edges"]),
        sign_fixes=int(st["fixes"]),
        sign_errors=int(st["sign_errors"]),
        flat_bricks=int(st["flat"]),
    )

    node_child = np.ascontiguousarray(sparse.node_child, dtype=np.int32)
    node_value = float16_toward_zero(np.asarray(sparse.node_value, dtype=np.float64) * scale)
    node_value[node_child >= 0] = 0  # stored bricks carry no far value (docs/FORMAT.md)
    tile_child = np.ascontiguousarray(sparse.tile_child, dtype=np.int32)
    tile_value = float32_toward_zero(np.asarray(sparse.tile_value, dtype=np.float64) * scale)
    tile_value[tile_child >= 0] = 0

    tensors = {
        "brick_data": codes,
        "brick_offset": offsets,
        "brick_scale": scales,
        "node_child": node_child,
        "node_coord": np.ascontiguousarray(sparse.node_coord, dtype=np.int32),
        "node_value": node_value,
        "tile_child": tile_child,
        "tile_value": tile_value,
    }
    from sdfbake import __version__

    matrix = np.asarray(world_from_canonical, dtype=np.float64)
    metadata = {
        "format": FORMAT_NAME,
        "format_version": str(FORMAT_VERSION),
        "resolution": str(resolution),
        "voxel_size": _json_float(voxel_size),
        "origin": json.dumps([float(v) for v in translation]),
        "world_from_canonical": json.dumps([[float(v) for v in row] for row in matrix]),
        "band_voxels": _json_float(float(sparse.band_voxels)),
        "bits": str(bits),
        "quant_max_error_voxels": _json_float(report.quant_max_error_voxels),
        "quant_rms_error_voxels": _json_float(report.quant_rms_error_voxels),
        "surface_shift_max_voxels": _json_float(report.surface_shift_max_voxels),
        "edge_crossing_shift_max_voxels": _json_float(report.edge_crossing_shift_max_voxels),
        "source_sha256": source_sha256,
        "source_name": source_name,
        "data_sha256": data_sha256(tensors),
        "created_by": f"sdfbake {__version__}",
    }
    return tensors, metadata, report


def float16_toward_zero(values: np.ndarray) -> np.ndarray:
    """float64 → float16, rounding toward zero (``|out| ≤ |in|``); ±inf kept, overflow → ±65504."""
    return round_toward_zero(_no_nan(values), np.float16)


def float32_toward_zero(values: np.ndarray) -> np.ndarray:
    """float64 → float32, rounding toward zero (``|out| ≤ |in|``); ±inf kept."""
    return round_toward_zero(_no_nan(values), np.float32)


def _no_nan(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if np.isnan(values).any():
        raise TileInputError("far-field values contain NaN")
    return values


def quantize_bricks(
    values: np.ndarray, bits: int, multiplier: float = 1.0, voxel_size: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """Per-brick affine codes for ``values`` (m, 729) float32/float64 samples × ``multiplier``.

    The compiled core (``_core.quantize_bricks``, renderer/include/sdfbake/quantize.h): the code
    lattice is placed so that zero falls half-way between two codes (``offset = -(k + 1/2)·scale``,
    one code of the range spent on it), so nearest-code rounding keeps every sample's sign and
    errs by ≤ scale/2; the float32 map still brackets the values (``offset ≤ min``,
    ``offset + scale·code_max ≥ max`` in float64), and where float32 rounding of the map moves
    that boundary off zero, a code with the wrong sign moves one code toward its side.
    Returns (codes (m, 729) uint8/uint16, offset (m,) float32, scale (m,) float32, stats: the
    measured errors in units of ``voxel_size``). tests/quantize_reference.py states the same
    arithmetic in numpy; the two agree bit for bit.
    """
    from sdfbake.renderer import _core

    values = np.ascontiguousarray(values)
    if values.dtype not in (np.float32, np.float64):
        values = values.astype(np.float64)
    return _core.quantize_bricks(values.reshape(-1, 729), float(multiplier), float(voxel_size), int(bits))


def _split_transform(world_from_canonical: np.ndarray) -> tuple[float, np.ndarray]:
    """(4, 4) uniform scale + translation → (s, t); anything else is refused."""
    m = np.asarray(world_from_canonical, dtype=np.float64)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise TileInputError(
            f"world_from_canonical must be a finite 4x4 matrix, got shape {m.shape}"
        )
    s = float(m[0, 0])
    if not s > 0:
        raise TileInputError(f"world_from_canonical must scale by s > 0, got s = {s}")
    linear = m[:3, :3]
    if np.abs(linear - s * np.eye(3)).max() > 1e-9 * s or np.abs(m[3] - [0, 0, 0, 1]).max() > 0:
        raise TileInputError(
            "world_from_canonical must be a uniform scale plus a translation "
            f"(diag(s, s, s), last row 0 0 0 1), got {m.tolist()}"
        )
    return s, m[:3, 3].copy()


def _check_sparse(sparse: Any) -> int:
    """Shapes and index ranges of the hand-over from the sdf stage; returns N."""
    n = int(sparse.resolution)
    if n <= 0 or n % BRICK:
        raise TileInputError(f"resolution must be a positive multiple of {BRICK}, got {n}")
    if not math.isclose(float(sparse.voxel_size), 1.0 / n, rel_tol=1e-9):
        raise TileInputError(
            f"voxel_size {sparse.voxel_size} is not 1/resolution (canonical units)"
        )
    blocks = n // BRICK
    t = -(-blocks // TILE)
    shapes = {
        "tile_child": (t, t, t),
        "tile_value": (t, t, t),
    }
    for name, shape in shapes.items():
        if np.shape(getattr(sparse, name)) != shape:
            raise TileInputError(
                f"{name} must have shape {shape}, got {np.shape(getattr(sparse, name))}"
            )
    n_nodes = np.shape(sparse.node_child)[0] if np.ndim(sparse.node_child) else -1
    if np.shape(sparse.node_child) != (n_nodes, TILE, TILE, TILE):
        raise TileInputError(f"node_child must be (n, 8, 8, 8), got {np.shape(sparse.node_child)}")
    if np.shape(sparse.node_value) != (n_nodes, TILE, TILE, TILE):
        raise TileInputError(
            f"node_value must be {(n_nodes, TILE, TILE, TILE)}, got {np.shape(sparse.node_value)}"
        )
    if np.shape(sparse.node_coord) != (n_nodes, 3):
        raise TileInputError(
            f"node_coord must be ({n_nodes}, 3), got {np.shape(sparse.node_coord)}"
        )
    values = np.asarray(sparse.brick_values)
    nb = values.shape[0] if values.ndim else -1
    if values.shape != (nb, BRICK_SAMPLES, BRICK_SAMPLES, BRICK_SAMPLES):
        raise TileInputError(f"brick_values must be (n, 9, 9, 9), got {values.shape}")
    if not np.isfinite(values).all():
        raise TileInputError("brick_values contain non-finite samples")
    tile_child = np.asarray(sparse.tile_child)
    node_child = np.asarray(sparse.node_child)
    if tile_child.size and (tile_child.min() < -1 or tile_child.max() >= n_nodes):
        raise TileInputError(f"tile_child indices must lie in [-1, {n_nodes})")
    if node_child.size and (node_child.min() < -1 or node_child.max() >= nb):
        raise TileInputError(f"node_child indices must lie in [-1, {nb})")
    stored = np.sort(node_child[node_child >= 0])
    if not np.array_equal(stored, np.arange(nb)):
        raise TileInputError("node_child must reference every brick exactly once")
    brick_coord = getattr(sparse, "brick_coord", None)
    if brick_coord is not None and nb:
        node, lx, ly, lz = np.nonzero(node_child >= 0)
        derived = np.empty((nb, 3), dtype=np.int64)
        derived[node_child[node, lx, ly, lz]] = np.asarray(sparse.node_coord, dtype=np.int64)[
            node
        ] * TILE + np.stack([lx, ly, lz], 1)
        if not np.array_equal(np.asarray(brick_coord), derived):
            raise TileInputError("brick_coord disagrees with the bricks' places in node_child")
        if derived.max() >= blocks:
            raise TileInputError(f"a stored brick lies outside the {blocks}^3 bricks of the domain")
    return n


def _json_float(x: float) -> str:
    return json.dumps(float(x))


# ---- the file ------------------------------------------------------------------------------------


NO_BRICK = 0xFFFF  # node_child_rel: far-field slot


def encode_node_children(node_child: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-memory ``node_child`` (n, 8, 8, 8) int32 brick indices (−1 far) → the file's
    ``node_child_rel`` (n, 8, 8, 8) uint16 (index − the node's first brick; 0xFFFF far) and
    ``node_first_brick`` (n,) int32. Bricks are numbered node by node (docs/FORMAT.md), so a
    node's bricks lie in ``[first, first + 512)`` and two bytes per slot suffice."""
    node_child = np.asarray(node_child, dtype=np.int64)
    n = node_child.shape[0]
    flat = node_child.reshape(n, -1)
    stored = flat >= 0
    big = np.iinfo(np.int64).max
    first = np.where(stored.any(axis=1), np.where(stored, flat, big).min(axis=1), 0) if n else \
        np.zeros(0, dtype=np.int64)
    rel = flat - first[:, None]
    if n and ((rel[stored] < 0).any() or (rel[stored] >= TILE**3).any()):
        raise TileInputError("a node's bricks are not numbered within 512 of each other")
    rel = np.where(stored, rel, NO_BRICK).astype("<u2").reshape(node_child.shape)
    return rel, first.astype("<i4")


def file_tensors(tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The tensors as the file stores them (``node_child`` encoded; see encode_node_children)."""
    if "node_child" not in tensors:
        return dict(tensors)
    out = {k: v for k, v in tensors.items() if k != "node_child"}
    out["node_child_rel"], out["node_first_brick"] = encode_node_children(tensors["node_child"])
    return out


def tensor_layout(tensors: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray]]:
    """The order of the tensor byte section: widest dtype first, then by name (in-memory
    tensors are first encoded as the file stores them, :func:`file_tensors`).

    Every tensor then starts at a multiple of its item size (the header is padded to 8 bytes),
    so each one can be memory-mapped as an aligned array; plain name order would put the
    float32 tensors after an 8-bit ``brick_data`` of odd size.
    """
    arrays = []
    for name, arr in file_tensors(tensors).items():
        arr = np.asarray(arr)
        if arr.dtype.name not in SAFETENSORS_DTYPES:
            raise TileInputError(f"tensor {name!r}: dtype {arr.dtype} is not one the format writes")
        arrays.append((name, np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))))
    return sorted(arrays, key=lambda item: (-item[1].dtype.itemsize, item[0]))


def _chunks(layout: list[tuple[str, np.ndarray]]) -> Iterator[memoryview]:
    for _, arr in layout:
        yield memoryview(arr.reshape(-1)).cast("B")


def data_sha256(tensors: dict[str, np.ndarray]) -> str:
    """SHA-256 of the tensor byte section exactly as :func:`write_grid` lays it out."""
    digest = hashlib.sha256()
    for chunk in _chunks(tensor_layout(tensors)):
        digest.update(chunk)
    return digest.hexdigest()


def encode_header(tensors: dict[str, np.ndarray], metadata: dict[str, str]) -> bytes:
    """The 8-byte length + JSON header (padded with spaces to 8 bytes); sets ``data_sha256``."""
    layout = tensor_layout(tensors)
    meta = {str(k): str(v) for k, v in metadata.items()}
    meta["data_sha256"] = data_sha256(tensors)
    header: dict[str, Any] = {"__metadata__": meta}
    begin = 0
    for name, arr in layout:
        end = begin + arr.nbytes
        header[name] = {
            "dtype": SAFETENSORS_DTYPES[arr.dtype.name],
            "shape": list(arr.shape),
            "data_offsets": [begin, end],
        }
        begin = end
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=True).encode("ascii")
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text


def write_grid(path: str | Path, tensors: dict[str, np.ndarray], metadata: dict[str, str]) -> None:
    """Write the safetensors grid file atomically; same tensors + metadata → same bytes."""
    header = encode_header(tensors, metadata)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(header)
        f.writelines(_chunks(tensor_layout(tensors)))


# ---- the adapter ---------------------------------------------------------------------------------


def tile_file(
    sparse: Any,
    out_path: str | Path,
    world_from_canonical: np.ndarray,
    bits: int,
    source_path: str | Path,
    source_sha256: str | None = None,
) -> dict[str, Any]:
    """Quantize ``sparse`` and write ``out_path``; returns the report plus file size figures.

    ``source_sha256``: the source mesh's hash when the caller has it (repair.json records
    it); otherwise the source file is hashed here.
    """
    source_path = Path(source_path)
    try:
        source_sha = source_sha256 or sha256_file(source_path)
    except OSError as exc:
        raise BakeError(
            source_path, "tile", f"cannot read the source mesh: {exc.strerror}"
        ) from None
    try:
        tensors, metadata, report = quantize(
            sparse,
            bits,
            world_from_canonical,
            source_sha256=source_sha,
            source_name=source_path.name,
        )
    except TileInputError as exc:
        raise BakeError(source_path, "tile", str(exc)) from None
    write_grid(out_path, tensors, metadata)
    size = Path(out_path).stat().st_size
    n = int(sparse.resolution)
    return {
        **report.to_dict(),
        "path": str(out_path),
        "bytes": size,
        "bytes_per_dense_voxel": size / float(n) ** 3,
        "bytes_per_brick_voxel": size / max(1, report.n_bricks * BRICK**3),
    }


def tile_result_dir(d: Path, cfg: Any, source: str) -> dict[str, Any]:
    """The tile stage's file adapter: ``d/sdf_exact.npz`` (with ``repair.json``'s frame and
    ``sdf.json``'s figures) → ``d/sdf.safetensors``, ``d/sdf.vdb`` (``cfg.vdb``) and
    ``d/bake.json`` (what was baked, timings, counts, sizes, errors, the grid's hash), which it
    returns. ``source`` names the mesh in errors and records."""
    import time

    from sdfbake.pipeline.atomic import write_json
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.pipeline.sdf import jsonable, load_sparse

    src = source
    repair = json.loads((d / "repair.json").read_text())
    sdf_report = json.loads((d / "sdf.json").read_text())
    world_from_canonical = np.asarray(repair["world_from_canonical"], dtype=np.float64)
    sparse = load_sparse(d / "sdf_exact.npz")
    t0 = time.perf_counter()
    tile_report = tile_file(sparse, d / "sdf.safetensors", world_from_canonical, cfg.bits, src,
                            repair.get("source_sha256"))
    t_tile = time.perf_counter() - t0
    grid = load_grid(d / "sdf.safetensors", verify=False)  # just written; hashed below
    t_vdb = None
    if cfg.vdb:
        from sdfbake.renderer.vdb import write_vdb

        t0 = time.perf_counter()
        write_vdb(d / "sdf.vdb", grid)
        t_vdb = time.perf_counter() - t0
    bake = {
        "name": d.name,
        "source": src,
        "source_sha256": repair.get("source_sha256"),
        "repair_path": repair.get("report", {}).get("path"),
        "resolution": grid.resolution,
        "voxel_size": grid.voxel_size,
        "bits": cfg.bits,
        "seconds": {"repair": repair.get("report", {}).get("timings", {}).get("total_s"),
                    "sdf": sdf_report.get("seconds"), "tile": t_tile, "vdb": t_vdb},
        "counts": {"bricks": grid.n_bricks, "nodes": grid.n_nodes,
                   "queries": sdf_report.get("queries")},
        "sizes": {"grid_bytes": tile_report["bytes"],
                  "vdb_bytes": (d / "sdf.vdb").stat().st_size if cfg.vdb else None,
                  "bytes_per_dense_voxel": tile_report["bytes_per_dense_voxel"],
                  "bytes_per_brick_voxel": tile_report["bytes_per_brick_voxel"]},
        "errors": jsonable(tile_report),
        "grid_sha256": sha256_file(d / "sdf.safetensors"),
    }
    write_json(d / "bake.json", bake)
    return bake
