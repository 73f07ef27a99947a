"""Mesh files in and out: ``load_mesh`` (OBJ, PLY, STL, OFF, glTF/GLB) and ``save_ply``.

Every file is checked before and after the parsing library: libraries accept garbage
silently (pymeshlab drops OBJ faces that index missing vertices, drops NaN vertices, reads
relative indices that point before the first vertex as if they were valid), so OBJ, OFF and
STL are parsed here, PLY goes through pymeshlab after a header/size check of our own, and
glTF goes through pyvista/VTK. Whatever goes wrong is a ``BakeError(path, "load", ...)``.
"""

from __future__ import annotations

import logging
import re
import warnings
from pathlib import Path

import numpy as np

from sdfbake.pipeline.atomic import atomic_path
from sdfbake.pipeline.errors import BakeError

log = logging.getLogger(__name__)

STAGE = "load"
MAX_ABS_COORD = 1e15  # beyond this a coordinate is a corrupt file, not a real model
SUFFIXES = (".obj", ".ply", ".stl", ".off", ".gltf", ".glb")


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh. Returns ``V`` (n, 3) float64 and ``F`` (m, 3) int64 (polygons are
    fan-triangulated). Raises :class:`BakeError` (stage ``"load"``) for anything unusable."""
    path = Path(path)
    data = _read_bytes(path)
    suffix = path.suffix.lower()
    readers = {
        ".obj": _read_obj,
        ".off": _read_off,
        ".stl": _read_stl,
        ".ply": _read_ply,
        ".gltf": _read_gltf,
        ".glb": _read_gltf,
    }
    if suffix not in readers:
        raise BakeError(
            path, STAGE, f"unsupported file type {suffix!r}", f"use one of {', '.join(SUFFIXES)}"
        )
    V, F = readers[suffix](path, data)
    V = np.ascontiguousarray(V, dtype=np.float64).reshape(-1, 3)
    F = np.ascontiguousarray(F, dtype=np.int64).reshape(-1, 3)
    validate_mesh(path, V, F)
    log.info("%s: loaded %d vertices, %d triangles", path.name, len(V), len(F))
    return V, F


def validate_coordinates(path: str | Path, V: np.ndarray) -> None:
    """Raise ``BakeError`` unless V (n, 3) is non-empty, finite and of sane magnitude."""
    if len(V) == 0:
        raise BakeError(path, STAGE, "no vertices")
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise BakeError(
            path,
            STAGE,
            f"NaN/Inf coordinates at vertex {i} ({int(bad.sum())} of {len(V)} vertices)",
        )
    if np.abs(V).max() > MAX_ABS_COORD:
        raise BakeError(
            path, STAGE, f"absurd coordinates (|x| up to {np.abs(V).max():.3g} > {MAX_ABS_COORD:g})"
        )


def validate_mesh(path: str | Path, V: np.ndarray, F: np.ndarray) -> None:
    """Raise ``BakeError`` unless V (n, 3) is finite and sane and F (m, 3) indexes it and has at
    least one non-degenerate triangle."""
    validate_coordinates(path, V)
    if len(F) == 0:
        raise BakeError(
            path, STAGE, "no faces (a point cloud?)", "the baker needs a closed triangle surface"
        )
    if F.min() < 0:
        raise BakeError(path, STAGE, f"negative vertex index {int(F.min())} in a face")
    if F.max() >= len(V):
        # OBJ counts vertices from 1, PLY and OFF from 0: say it the way the file does
        first = 1 if str(path).lower().endswith(".obj") else 0
        raise BakeError(
            path,
            STAGE,
            f"a face references missing vertex {int(F.max()) + first} (counted from {first}; "
            f"the file has {len(V)} vertices)",
        )
    e1 = V[F[:, 1]] - V[F[:, 0]]  # (m, 3)
    e2 = V[F[:, 2]] - V[F[:, 0]]
    twice_area = np.linalg.norm(np.cross(e1, e2), axis=1)  # (m,)
    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    if not (twice_area > 1e-12 * diag * diag).any():
        raise BakeError(path, STAGE, f"all {len(F)} faces are degenerate (zero area)")


def save_ply(path: str | Path, V: np.ndarray, F: np.ndarray) -> None:
    """Write V (n, 3) as float64 and F (m, 3) as int32 to a binary little-endian PLY, atomically."""
    V = np.ascontiguousarray(V, dtype="<f8").reshape(-1, 3)
    F = np.asarray(F).reshape(-1, 3)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by sdfbake\n"
        f"element vertex {len(V)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    faces = np.empty(len(F), dtype=[("n", "u1"), ("idx", "<i4", (3,))])  # packed, 13 bytes a face
    faces["n"] = 3
    faces["idx"] = F
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(header)
        f.write(V.tobytes())
        f.write(faces.tobytes())


# --- readers: each takes (path, file bytes) and returns (V, F) arrays ---------------------------


def _read_bytes(path: Path) -> bytes:
    if not path.exists():
        raise BakeError(path, STAGE, "file not found")
    if not path.is_file():
        raise BakeError(path, STAGE, "not a regular file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BakeError(path, STAGE, f"cannot read the file: {exc.strerror}") from None
    if not data:
        raise BakeError(path, STAGE, "empty file (0 bytes)")
    return data


def _text(path: Path, data: bytes, kind: str) -> str:
    """Decode a text format; binary garbage (NUL bytes, invalid UTF-8) is refused."""
    if b"\0" in data[:65536]:
        raise BakeError(path, STAGE, f"not a text {kind} file (binary bytes)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise BakeError(path, STAGE, f"not a text {kind} file (invalid UTF-8)") from None


def _floats(path: Path, tokens: list[str], where: str) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError:
        raise BakeError(path, STAGE, f"malformed number at {where}") from None


def _fan(poly: list[int]) -> list[tuple[int, int, int]]:
    """A polygon (k ≥ 3 indices) → k − 2 triangles sharing its first vertex."""
    return [(poly[0], poly[i], poly[i + 1]) for i in range(1, len(poly) - 1)]


def _read_obj(path: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    text = _text(path, data, "OBJ")
    fast = _read_obj_plain(data)
    return fast if fast is not None else _read_obj_checked(path, text)


def _read_obj_plain(data: bytes | str) -> tuple[np.ndarray, np.ndarray] | None:
    """The common OBJ — ``v x y z`` lines, triangles of positive indices (``f a b c``,
    ``f a/t/n …``), other statements ignored — read in one compiled pass
    (``_core.read_plain_obj``, the GIL released: the shipped bunny in 7 ms, against 138 ms for
    regular expressions and numpy's text parser; ``load_mesh`` 28 against 157 ms). None for
    anything else (polygons, negative or out-of-range indices, extra vertex columns, numbers in
    other forms, leading blanks, tabs after v/f, a line that is not a statement): the checked
    parser then reads it and names the problem. Where both read a file they give the same
    arrays (tested, also on seeded mutants)."""
    from sdfbake.renderer import _core

    return _core.read_plain_obj(data.encode("utf-8") if isinstance(data, str) else data)


def _read_obj_checked(path: Path, text: str) -> tuple[np.ndarray, np.ndarray]:
    verts: list[list[float]] = []
    tris: list[tuple[int, int, int]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            if len(parts) < 4:
                raise BakeError(path, STAGE, f"line {lineno}: a vertex needs 3 coordinates")
            verts.append(_floats(path, parts[1:4], f"line {lineno}"))
        elif parts[0] == "f":
            poly = []
            for tok in parts[1:]:
                try:
                    idx = int(tok.split("/", 1)[0])
                except ValueError:
                    raise BakeError(
                        path, STAGE, f"line {lineno}: malformed face index {tok!r}"
                    ) from None
                if idx == 0:
                    raise BakeError(path, STAGE, f"line {lineno}: face index 0 (OBJ counts from 1)")
                # negative = relative to the vertices read so far; -1 is the last one
                poly.append(idx - 1 if idx > 0 else len(verts) + idx)
                if poly[-1] < 0:
                    raise BakeError(
                        path,
                        STAGE,
                        f"line {lineno}: negative index {idx} points before the first vertex",
                    )
            if len(poly) < 3:
                raise BakeError(path, STAGE, f"line {lineno}: a face needs at least 3 vertices")
            tris.extend(_fan(poly))
        elif not parts[0].isascii() or not (parts[0][0].isalpha() or parts[0][0] == "#"):
            raise BakeError(path, STAGE, f"line {lineno}: not an OBJ statement {parts[0][:20]!r}")
    if not verts:
        raise BakeError(path, STAGE, "no vertices (not an OBJ file?)")
    return np.array(verts), np.array(tris, dtype=np.int64).reshape(-1, 3)


def _read_off(path: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    text = _text(path, data, "OFF")
    lines = [ln.split("#", 1)[0].split() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not lines[0][0].endswith("OFF"):
        raise BakeError(path, STAGE, "not an OFF file (no OFF header)")
    head = lines[0][1:] or (lines[1] if len(lines) > 1 else [])
    body = lines[2:] if not lines[0][1:] else lines[1:]
    try:
        nv, nf = int(head[0]), int(head[1])
    except (IndexError, ValueError):
        raise BakeError(path, STAGE, "malformed OFF counts line") from None
    if nv < 0 or nf < 0 or len(body) < nv + nf:
        raise BakeError(
            path,
            STAGE,
            f"truncated OFF: header declares {nv} vertices and {nf} faces, "
            f"file has {len(body)} data lines",
        )
    verts = [_floats(path, ln[:3], f"vertex {i}") for i, ln in enumerate(body[:nv])]
    if any(len(v) < 3 for v in verts):
        raise BakeError(path, STAGE, "an OFF vertex needs 3 coordinates")
    tris: list[tuple[int, int, int]] = []
    for i, ln in enumerate(body[nv : nv + nf]):
        try:
            k = int(ln[0])
            poly = [int(t) for t in ln[1 : 1 + k]]
        except ValueError:
            raise BakeError(path, STAGE, f"malformed OFF face {i}") from None
        if k < 3 or len(poly) < k:
            raise BakeError(path, STAGE, f"OFF face {i} has fewer than 3 vertices")
        tris.extend(_fan(poly))
    return np.array(verts, dtype=np.float64).reshape(-1, 3), np.array(tris, dtype=np.int64).reshape(
        -1, 3
    )


_STL_VERTEX = re.compile(rb"vertex\s+(\S+)\s+(\S+)\s+(\S+)")


def _read_stl(path: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    n = int(np.frombuffer(data, "<u4", 1, 80)[0]) if len(data) >= 84 else -1
    binary_size = 84 + 50 * n
    looks_ascii = data.lstrip()[:5].lower() == b"solid" and b"facet" in data[:4096]
    if looks_ascii and len(data) != binary_size:
        coords = _STL_VERTEX.findall(data)
        if not coords or len(coords) % 3:
            raise BakeError(
                path, STAGE, f"malformed ASCII STL ({len(coords)} vertices, not a multiple of 3)"
            )
        try:
            soup = np.array(coords, dtype=np.float64)  # (3m, 3)
        except ValueError:
            raise BakeError(path, STAGE, "malformed number in ASCII STL") from None
    else:
        if n < 0 or len(data) < binary_size:
            declared = (
                f"header declares {n} triangles ({binary_size} bytes)"
                if n >= 0
                else "no 84-byte header"
            )
            raise BakeError(
                path,
                STAGE,
                f"truncated or corrupt binary STL: {declared}, file has {len(data)} bytes",
            )
        rec = np.frombuffer(
            data,
            dtype=[("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")],
            count=n,
            offset=84,
        )
        soup = rec["v"].reshape(-1, 3).astype(np.float64)  # (3m, 3)
    if len(soup) == 0:
        raise BakeError(path, STAGE, "no faces (STL with 0 triangles)")
    # STL stores every triangle's corners separately: weld exactly equal ones
    V, inverse = np.unique(soup, axis=0, return_inverse=True)
    return V, inverse.reshape(-1, 3)


_PLY_TYPES = {
    "char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "i2", "ushort": "u2",
    "int16": "i2", "uint16": "u2", "int": "i4", "uint": "u4", "int32": "i4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def _ply_elements(path: Path, header: list[str]) -> list[tuple[str, int, list[list[str]]]]:
    """Header lines → [(element name, count, [property fields...])] in file order."""
    elements: list[tuple[str, int, list[list[str]]]] = []
    for line in header:
        parts = line.split()
        try:
            if parts[0] == "element":
                elements.append((parts[1], int(parts[2]), []))
            elif parts[0] == "property":
                props = parts[1:]
                types = props[1:3] if props[0] == "list" else props[:1]
                if (
                    not elements
                    or any(t not in _PLY_TYPES for t in types)
                    or len(props) < (4 if props[0] == "list" else 2)
                ):
                    raise ValueError(line)
                elements[-1][2].append(props)
        except (IndexError, ValueError):
            raise BakeError(path, STAGE, f"corrupt PLY header line {line[:40]!r}") from None
        if elements and elements[-1][1] < 0:
            raise BakeError(
                path, STAGE, f"corrupt PLY header: negative count for {elements[-1][0]!r}"
            )
    return elements


def _ply_min_body_size(elements: list[tuple[str, int, list[list[str]]]]) -> int:
    """Smallest body a binary PLY with these elements can have (lists of ``face`` elements
    hold at least a triangle, others may be empty): a shorter file is certainly truncated."""
    total = 0
    for name, count, props in elements:
        for p in props:
            if p[0] == "list":
                items = 3 if name == "face" else 0
                total += count * (int(_PLY_TYPES[p[1]][1]) + items * int(_PLY_TYPES[p[2]][1]))
            else:
                total += count * int(_PLY_TYPES[p[0]][1])
    return total


def _ply_vertex_xyz(data: bytes, body_start: int, fmt: str, elements) -> np.ndarray | None:
    """x, y, z of the vertex element (n, 3), read here because pymeshlab silently drops
    NaN/Inf vertices. None when elements with lists come first (then only counts are checked)."""
    offset, lines_before = body_start, 0
    for name, count, props in elements:
        names = [p[-1] for p in props]
        if any(p[0] == "list" for p in props):
            return None
        if name == "vertex":
            if not {"x", "y", "z"} <= set(names):
                return None
            cols = [names.index(c) for c in "xyz"]
            if fmt == "ascii":
                rows = (
                    data[body_start:]
                    .decode("ascii", "replace")
                    .split("\n")[lines_before : lines_before + count]
                )
                table = [r.split() for r in rows]
                try:
                    return np.array(
                        [[float(r[c]) for c in cols] for r in table], dtype=np.float64
                    ).reshape(-1, 3)
                except (IndexError, ValueError):
                    return None  # let the parser report it
            endian = "<" if fmt == "binary_little_endian" else ">"
            dtype = np.dtype([(f"p{i}", endian + _PLY_TYPES[p[0]]) for i, p in enumerate(props)])
            rec = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
            return np.stack([rec[f"p{c}"].astype(np.float64) for c in cols], axis=1)
        offset += count * sum(int(_PLY_TYPES[p[0]][1]) for p in props)
        lines_before += count
    return None


def _read_ply(path: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    if not data.startswith(b"ply"):
        raise BakeError(path, STAGE, "not a PLY file (no 'ply' magic)")
    end = data.find(b"end_header")
    if end < 0:
        raise BakeError(path, STAGE, "corrupt PLY: no end_header")
    newline = data.find(b"\n", end)
    body_start = newline + 1 if newline >= 0 else len(data)
    header = [
        ln.strip() for ln in data[:end].decode("ascii", "replace").splitlines()[1:] if ln.strip()
    ]
    header = [ln for ln in header if not ln.startswith(("comment", "obj_info"))]
    formats = [ln.split()[1] for ln in header if ln.startswith("format") and len(ln.split()) > 1]
    if not formats or formats[0] not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise BakeError(path, STAGE, "corrupt PLY: missing or unknown format line")
    elements = _ply_elements(path, [ln for ln in header if not ln.startswith("format")])
    if formats[0] != "ascii":
        need, have = _ply_min_body_size(elements), len(data) - body_start
        if have < need:
            raise BakeError(
                path,
                STAGE,
                f"truncated binary PLY: the header needs at least {need} data bytes, "
                f"the file has {have}",
            )
    xyz = _ply_vertex_xyz(data, body_start, formats[0], elements)
    if xyz is not None:
        validate_coordinates(path, xyz)
    V, F = _read_with_pymeshlab(path)
    declared = sum(count for name, count, _ in elements if name == "vertex")
    if len(V) != declared:
        raise BakeError(
            path, STAGE, f"the PLY declares {declared} vertices but only {len(V)} could be read"
        )
    return V, F


def _read_with_pymeshlab(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import pymeshlab

    ms = pymeshlab.MeshSet()
    try:
        ms.load_new_mesh(str(path))
    except pymeshlab.PyMeshLabException as exc:
        detail = str(exc).strip().splitlines()[-1].replace("Error details:", "").strip()
        raise BakeError(path, STAGE, f"cannot parse the file: {detail}") from None
    m = ms.current_mesh()
    return m.vertex_matrix(), m.face_matrix()


def _read_gltf(path: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    try:
        import pyvista as pv
    except ImportError:  # pragma: no cover - pyvista is a declared dependency
        raise BakeError(path, STAGE, "glTF needs pyvista, which is not installed") from None
    with warnings.catch_warnings(record=True) as caught:  # pyvista turns VTK errors into warnings
        warnings.simplefilter("always")
        try:
            obj = pv.read(str(path))
            if isinstance(obj, pv.MultiBlock):
                obj = obj.combine()
            surf = obj.extract_surface().triangulate()
        except Exception as exc:  # VTK raises many types; any of them means an unreadable file
            raise BakeError(path, STAGE, f"cannot parse the glTF file: {exc}") from None
    if surf.n_points == 0 or surf.n_cells == 0:
        why = "cannot parse the glTF file" if caught else "no triangles found in the glTF file"
        raise BakeError(path, STAGE, why)
    faces = surf.faces.reshape(-1, 4)  # (m, 4): 3, i, j, k after triangulate()
    return np.asarray(surf.points, dtype=np.float64), faces[:, 1:]
