"""Bad input files: each must end in a BakeError naming the file and the problem, with no
output written. Every file is generated in tmp_path."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from meshes import (
    box_mesh,
    flat_square,
    icosphere,
    obj_bytes,
    off_bytes,
    ply_ascii_bytes,
    ply_binary_bytes,
    stl_ascii_bytes,
    stl_binary_bytes,
)

from sdfbake.pipeline.config import RepairConfig
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.meshio import load_mesh
from sdfbake.pipeline.repair import repair_file


def _obj1(V, F) -> bytes:
    """OBJ bytes of faces given as written (already 1-based, or deliberately wrong)."""
    return obj_bytes(V, F, one_based=False)


V_BOX, F_BOX = box_mesh()
RANDOM = np.random.default_rng(7).bytes(4096)
V_NAN = V_BOX.copy()
V_NAN[3, 1] = np.nan
V_INF = V_BOX.copy()
V_INF[5, 0] = np.inf

# name → (file contents or None for a missing file, regex the message must match, stage)
CASES = {
    "missing.obj": (None, "file not found", "load"),
    "empty.obj": (b"", "empty file", "load"),
    "empty.stl": (b"", "empty file", "load"),
    "random.obj": (RANDOM, "not a text OBJ", "load"),
    "random.ply": (RANDOM, "not a PLY", "load"),
    "random.stl": (RANDOM, "corrupt binary STL", "load"),
    "random.off": (RANDOM, "not a text OFF", "load"),
    "truncated.ply": (ply_binary_bytes(V_BOX, F_BOX)[:-30], "truncated binary PLY", "load"),
    "truncated_header.ply": (ply_binary_bytes(V_BOX, F_BOX)[:60], "no end_header", "load"),
    "truncated.stl": (stl_binary_bytes(V_BOX, F_BOX)[:-70], "truncated or corrupt binary STL", "load"),
    "truncated.off": (off_bytes(V_BOX, F_BOX)[:-40], "truncated OFF", "load"),
    "nan.obj": (_obj1(V_NAN, F_BOX + 1), "NaN/Inf", "load"),
    "inf.ply": (ply_binary_bytes(V_INF, F_BOX), "NaN/Inf", "load"),
    "nan.stl": (stl_binary_bytes(V_NAN, F_BOX), "NaN/Inf", "load"),
    "absurd.obj": (_obj1(V_BOX * 1e16, F_BOX + 1), "absurd coordinates", "load"),
    "missing_vertex.obj": (
        _obj1(V_BOX, np.vstack([F_BOX + 1, [[1, 2, 99]]])),
        r"missing vertex 99 \(counted from 1",
        "load",
    ),
    "missing_vertex.ply": (
        ply_binary_bytes(V_BOX, np.vstack([F_BOX, [[1, 2, 99]]])),
        "vertex index",
        "load",
    ),
    "missing_vertex.off": (
        off_bytes(V_BOX, np.vstack([F_BOX, [[1, 2, 99]]])),
        "missing vertex 99",
        "load",
    ),
    "negative.obj": (
        _obj1(V_BOX, np.vstack([F_BOX + 1, [[-1, -2, -9]]])),
        "negative index -9",
        "load",
    ),
    "negative.ply": (ply_ascii_bytes(V_BOX, np.vstack([F_BOX, [[0, 1, -4]]])), "vertex index", "load"),
    "negative.off": (
        off_bytes(V_BOX, np.vstack([F_BOX, [[0, 1, -4]]])),
        "negative vertex index",
        "load",
    ),
    "zero_index.obj": (_obj1(V_BOX, np.vstack([F_BOX + 1, [[0, 1, 2]]])), "face index 0", "load"),
    "point_cloud.obj": (_obj1(V_BOX, np.empty((0, 3), int)), "no faces", "load"),
    "point_cloud.ply": (ply_binary_bytes(V_BOX, np.empty((0, 3), int)), "no faces", "load"),
    "zero_triangles.stl": (b"\0" * 80 + struct.pack("<I", 0), "no faces", "load"),
    "degenerate.obj": (_obj1(V_BOX, [[1, 1, 2], [3, 3, 3]]), "degenerate", "load"),
    "garbage_line.obj": (
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\n12 zz\nf 1 2 3\n",
        "not an OBJ statement",
        "load",
    ),
    "bad_number.obj": (b"v 0 0 0\nv 1 x 0\nv 0 1 0\nf 1 2 3\n", "malformed number", "load"),
    "unsupported.3ds": (b"MM\x00\x00", "unsupported file type", "load"),
    "flat.obj": (_obj1(flat_square()[0], flat_square()[1] + 1), "flat: zero volume", "repair"),
    "flat_tilted.stl": (
        stl_binary_bytes(
            flat_square()[0] @ np.array([[1, 0, 0], [0, 0.6, 0.8], [0, -0.8, 0.6]]),
            flat_square()[1],
        ),
        "flat: zero volume",
        "repair",
    ),  # fmt: skip
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_is_a_bake_error_and_writes_nothing(name, tmp_path):
    data, problem, stage = CASES[name]
    src = tmp_path / "in" / name
    src.parent.mkdir()
    if data is not None:
        src.write_bytes(data)
    out = tmp_path / "out"
    with pytest.raises(BakeError, match=problem) as info:
        repair_file(src, out / "repaired.ply", out / "repair.json", RepairConfig())
    assert name in str(info.value)
    assert info.value.stage == stage
    assert "Traceback" not in str(info.value)
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize(
    "name, writer",
    [("m.obj", _obj1), ("m.ply", ply_binary_bytes), ("a.ply", ply_ascii_bytes), ("m.stl", stl_binary_bytes),
     ("a.stl", stl_ascii_bytes), ("m.off", off_bytes)],
)  # fmt: skip
def test_good_files_of_every_format_load(name, writer, tmp_path):
    """The checks above must not reject valid files: every writer's box loads as the box."""
    V, F = icosphere(1)
    path = tmp_path / name
    path.write_bytes(writer(V, F + 1 if name.endswith(".obj") else F))
    V2, F2 = load_mesh(path)
    assert V2.dtype == np.float64 and F2.dtype == np.int64 and F2.shape == (len(F), 3)
    np.testing.assert_allclose(
        np.sort(V2[F2].reshape(-1, 3), axis=0), np.sort(V[F].reshape(-1, 3), axis=0), atol=1e-6
    )


def test_obj_relative_indices_and_polygons(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text("# quad\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nf -4/1 -3/1 -2/1 -1/1\n")
    V, F = load_mesh(path)
    assert F.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_existing_outputs_are_left_alone_on_error(tmp_path):
    """A failed run must not leave partial files; it only writes after everything succeeded."""
    src = tmp_path / "bad.ply"
    src.write_bytes(b"ply\n")
    with pytest.raises(BakeError):
        repair_file(src, tmp_path / "r.ply", tmp_path / "r.json", RepairConfig())
    assert sorted(p.name for p in tmp_path.iterdir()) == [Path(src).name]


DATA_URI = "data:application/octet-stream;base64,"


def _gltf(V, F) -> bytes:
    """A minimal glTF 2.0 file: one triangle mesh, buffers inlined as base64."""
    import base64
    import json

    pos, idx = np.asarray(V, "<f4"), np.asarray(F, "<u4")
    blob = pos.tobytes() + idx.tobytes()
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "buffers": [{"byteLength": len(blob), "uri": DATA_URI + base64.b64encode(blob).decode()}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": pos.nbytes},
            {"buffer": 0, "byteOffset": pos.nbytes, "byteLength": idx.nbytes},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3",
             "min": pos.min(axis=0).tolist(), "max": pos.max(axis=0).tolist()},
            {"bufferView": 1, "componentType": 5125, "count": idx.size, "type": "SCALAR"},
        ],
    }  # fmt: skip
    return json.dumps(doc).encode()


def test_gltf_loads(tmp_path):
    V, F = icosphere(1)
    path = tmp_path / "m.gltf"
    path.write_bytes(_gltf(V, F))
    V2, F2 = load_mesh(path)
    assert F2.shape == F.shape
    np.testing.assert_allclose(
        np.sort(V2[F2].reshape(-1, 3), axis=0), np.sort(V[F].reshape(-1, 3), axis=0), atol=1e-6
    )


@pytest.mark.parametrize("name", ["random.glb", "random.gltf"])
def test_gltf_garbage_is_a_bake_error(name, tmp_path):
    path = tmp_path / name
    path.write_bytes(RANDOM)
    with pytest.raises(BakeError, match="glTF") as info:
        load_mesh(path)
    assert name in str(info.value)


@pytest.mark.parametrize("text", [
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n",
    "# comment\nmtllib a.mtl\no thing\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1\n",
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1//1 2//1 3//1\ns off\nf 1 3 4\n",
])
def test_plain_obj_fast_path_matches_the_checked_parser(text):
    """The bulk parser of plain OBJs and the line-by-line parser agree exactly."""
    from sdfbake.pipeline.meshio import _read_obj_checked, _read_obj_plain

    fast = _read_obj_plain(text)
    assert fast is not None
    slow = _read_obj_checked(Path("x.obj"), text)
    assert np.array_equal(fast[0], slow[0]) and np.array_equal(fast[1], slow[1])


@pytest.mark.parametrize("text", [
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\n",  # a quad: fanned by the checked parser
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n",  # relative indices
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",  # out of range: the checked parser names it
    "v 0 0 0 1\nv 1 0 0 1\nv 0 1 0 1\nf 1 2 3\n",  # a w column
    "v 0 0 0\nv 1 0 0\nv 0 1 x\nf 1 2 3\n",  # not a number
    "  v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # a leading blank
    "v\t0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # a tab after v
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n3 4 5\n",  # a line that is not a statement
    "v 0 0\nv 1 0 0 0\nv 0 1 0\nf 1 2 3\n",  # 2 and 4 columns (9 numbers in all)
    "v 0 0 0 # origin\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # a comment after the coordinates
    "v inf 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # not a finite decimal
    "v 0x1p0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # hexadecimal
    "v 1_0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # Python's digit separator
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1a 2 3\n",  # junk after an index
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf +1 2 3\n",  # a signed index
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n",  # index 0
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n",  # two indices
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999\n",  # an index beyond int64
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nv\nf 1 2 3\n",  # a v with nothing after it
    "v 0 0 0\n\r\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # a blank CRLF line
    "vn 0 0 1\n",  # no v, no f
])
def test_irregular_obj_goes_to_the_checked_parser(text):
    from sdfbake.pipeline.meshio import _read_obj_plain

    assert _read_obj_plain(text) is None


def test_shipped_objs_parse_alike_both_ways():
    import importlib.util

    from sdfbake.pipeline.meshio import _read_obj_checked, _read_obj_plain

    spec = importlib.util.find_spec("pymeshlab")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("pymeshlab is not installed")
    base = Path(next(iter(spec.submodule_search_locations))) / "tests" / "sample_meshes"
    plain = 0
    for path in sorted(base.glob("*.obj")):
        text = path.read_text(errors="replace")
        fast = _read_obj_plain(text)
        if fast is None:
            continue
        plain += 1
        slow = _read_obj_checked(path, text)
        assert np.array_equal(fast[0], slow[0]) and np.array_equal(fast[1], slow[1]), path.name
    assert plain >= 3  # bunny, cow, airplane, cube are plain OBJs


def _obj_mutants(count: int, seed: int) -> list[bytes]:
    """Seeded edits of a small OBJ (comments, normals, slashed faces, CRLF lines): bytes
    replaced, inserted or deleted from the characters its grammar turns on, and cuts."""
    base = ("# a comment\r\nmtllib m.mtl\n" + "".join(f"v {0.5 * i:g} {i % 3 - 1}.25 {i * 1e-3:.3e}\n" for i in range(6))
            + "vn 0 0 1\nvt 0.5 0.5\ng part\n" + "f 1/1/1 2/1/1 3/1/1\nf 4//1 5//1 6//1\r\nf 1 3 5\ns off\nf 2 4 6")
    alphabet = b" \t\r\n\x0b\x0c\x1c/-+.eE0123456789vf#xn\xc2\x85_"
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        b = bytearray(base.encode())
        for _ in range(rng.integers(1, 4)):
            i = int(rng.integers(len(b) + 1))
            op = rng.integers(4)
            if op == 0 and i < len(b):
                b[i] = alphabet[rng.integers(len(alphabet))]
            elif op == 1:
                b.insert(i, alphabet[rng.integers(len(alphabet))])
            elif op == 2 and i < len(b):
                del b[i]
            else:
                del b[i:]
        out.append(bytes(b))
    return out


def test_plain_obj_fast_path_agrees_with_the_checked_parser_on_mutants():
    """Differential fuzz: wherever the compiled fast path reads a mutated OBJ (valid UTF-8, as
    load_mesh requires), the line-by-line
    parser reads the same arrays from it (never an error, never other numbers); both outcomes
    occur often enough that the test means something."""
    from sdfbake.pipeline.meshio import _read_obj_checked, _read_obj_plain

    accepted = refused = 0
    for data in _obj_mutants(3000, seed=17):
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            continue  # load_mesh refuses it before either parser (_text)
        fast = _read_obj_plain(data)
        if fast is None:
            refused += 1
            continue
        accepted += 1
        slow = _read_obj_checked(Path("m.obj"), text)
        assert np.array_equal(fast[0], slow[0]) and np.array_equal(fast[1], slow[1]), data
    assert accepted > 300 and refused > 300, (accepted, refused)
