"""A generated corpus of hostile mesh files (nothing downloaded), shared by
tests/test_hostile.py and bench/bench_hostile.py.

``build_corpus()`` returns :class:`Case` objects: the file's name and bytes, what must happen
(``"ok"``: a correct grid; ``"error"``: a clear error; ``"either"``: one of the two, within the
time) and, for errors, a regex the recorded message must match. ``run_case`` runs one case
through the real stage chain (``run_chain`` up to ``tile``) and ``check_case`` judges how it
ended. Everything is seeded: the corpus is bit-identical on every run.
"""

from __future__ import annotations

import json
import re
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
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

SEED = 20240611
MAX_CASE_SECONDS = 60.0  # every case must end (baked or refused) within this
RESOLUTION = 64
# the base config of every case: small and quick, single worker, no VDB side output
BASE_OVERRIDES: dict[str, Any] = {
    "sdf": {"resolution": RESOLUTION, "workers": 1},
    "tile": {"vdb": False},
}
# what may remain in a failed mesh's folder besides what completed stages wrote
FAILURE_LEFTOVERS = {"error.json", "logs"}
# files each stage leaves when it completes (run_chain keeps them so a rerun resumes)
STAGE_OUTPUTS = {
    "repair": {"repaired.ply", "repair.json"},
    "sdf": {"sdf_exact.npz", "sdf.json"},
    "tile": {"sdf.safetensors", "bake.json"},
}


@dataclass(frozen=True)
class Case:
    name: str  # file name, the suffix picks the reader
    data: bytes
    expect: str  # "ok" | "error" | "either"
    what: str  # one line for the table
    reason: str = ""  # errors: regex the message must match (case-insensitive)
    stage: str | None = None  # errors: the stage that must fail
    overrides: dict[str, Any] = field(default_factory=dict)
    inside: tuple[float, float, float] | None = None  # ok: a world point inside the solid
    outside: tuple[float, float, float] | None = None  # ok: a world point outside it


def disjoint_tetrahedra(k: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """k³ disjoint outward tetrahedra on a lattice of spacing 1 → (V, F, centroids (k³, 3))."""
    tet_v = np.array([[0, 0, 0], [0.6, 0, 0], [0, 0.6, 0], [0, 0, 0.6]], np.float64)
    tet_f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int64)  # outward
    offsets = np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3)
    V = (offsets[:, None, :] + tet_v[None]).reshape(-1, 3).astype(np.float64)
    F = (np.arange(len(offsets))[:, None, None] * 4 + tet_f[None]).reshape(-1, 3)
    return V, F, offsets + tet_v.mean(axis=0)


def _truncate_at(data: bytes, fraction: float) -> bytes:
    return data[: int(len(data) * fraction)]


def build_corpus() -> list[Case]:
    rng = np.random.default_rng(SEED)
    V, F = icosphere(2)  # unit sphere at the origin, 320 faces
    Vb, Fb = box_mesh((-1, -1, -1), (1, 1, 1))
    inside, outside = (0.0, 0.0, 0.0), (0.95, 0.95, 0.95)
    cases: list[Case] = []

    def add(*args, **kw):
        cases.append(Case(*args, **kw))

    # controls: the same solid through every reader
    add("control_sphere.obj", obj_bytes(V, F), "ok", "valid icosphere (control)", inside=inside, outside=outside)
    add("control_box.stl", stl_binary_bytes(Vb, Fb), "ok", "valid binary STL box (control)",
        inside=inside, outside=(0.0, 0.0, 1.05))
    # empty and zero-byte
    for suffix in (".obj", ".ply", ".stl", ".off"):
        add(f"zero_bytes{suffix}", b"", "error", "0-byte file", r"empty file \(0 bytes\)", "repair")
    add("blank.obj", b"\n   \n# only a comment\n\n", "error", "whitespace and comments only", "no vertices", "repair")
    add("header_only.ply", b"ply\nformat ascii 1.0\nend_header\n", "error", "PLY header, no elements",
        r"no (faces|vertices)|cannot parse|0 vertices", "repair")
    # random bytes under every suffix
    for suffix in (".obj", ".ply", ".stl", ".off"):
        add(f"random_bytes{suffix}", rng.bytes(4096), "error", "4 KiB of random bytes",
            r"not a|binary|truncated|corrupt|invalid", "repair")
    n = 40
    add("random_records.stl", b"\0" * 80 + struct.pack("<I", n) + rng.bytes(50 * n), "error",
        "binary STL of the right size, random floats", r"NaN/Inf|absurd|degenerate|watertight|faces", "repair")
    add("random_body.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
        b"property float y\nproperty float z\nelement face 50\nproperty list uchar int vertex_indices\n"
        b"end_header\n" + rng.bytes(100 * 12 + 50 * 13), "error", "valid PLY header, random body",
        r"NaN/Inf|absurd|missing vertex|negative|cannot parse|degenerate|truncated|vertices", "repair")
    # truncated files
    add("truncated_ascii.ply", _truncate_at(ply_ascii_bytes(V, F), 0.7), "error", "ASCII PLY cut at 70%",
        r"cannot parse|truncated|declares|vertices|faces", "repair")
    add("truncated_binary.ply", _truncate_at(ply_binary_bytes(V, F), 0.7), "error", "binary PLY cut at 70%",
        r"truncated binary PLY", "repair")
    add("truncated_header.ply", _truncate_at(ply_binary_bytes(V, F), 0.02), "error", "PLY cut inside its header",
        r"end_header|corrupt|format", "repair")
    ascii_stl = stl_ascii_bytes(V, F)
    cut = ascii_stl.index(b"vertex", len(ascii_stl) // 2)  # in the middle of a facet's corners
    cut = ascii_stl.index(b"\n", cut) + 1
    add("truncated_ascii.stl", ascii_stl[:cut], "error", "ASCII STL cut inside a facet",
        r"malformed ASCII STL|not a multiple of 3", "repair")
    add("truncated_binary.stl", _truncate_at(stl_binary_bytes(V, F), 0.7), "error", "binary STL cut at 70%",
        r"truncated or corrupt binary STL", "repair")
    add("truncated_stl_header.stl", b"\0" * 40, "error", "STL shorter than its 84-byte header",
        r"no 84-byte header", "repair")
    add("truncated.off", _truncate_at(off_bytes(V, F), 0.6), "error", "OFF cut at 60%",
        r"truncated OFF|malformed", "repair")
    # non-finite and absurd coordinates
    Vn = V.copy()
    Vn[7, 1] = np.nan
    add("nan_vertex.obj", obj_bytes(Vn, F), "error", "one NaN coordinate", r"NaN/Inf coordinates at vertex 7", "repair")
    Vi = V.copy()
    Vi[3, 0] = np.inf
    add("inf_vertex.ply", ply_binary_bytes(Vi, F), "error", "one +Inf coordinate (binary PLY)",
        r"NaN/Inf coordinates", "repair")
    add("inf_vertex.stl", stl_binary_bytes(Vi, F), "error", "one +Inf coordinate (binary STL)",
        r"NaN/Inf coordinates", "repair")
    Vh = V.copy()
    Vh[5] = 1e30
    add("huge_1e30.obj", obj_bytes(Vh, F), "error", "a vertex at 1e30", r"absurd coordinates", "repair")
    add("huge_1e30.stl", stl_binary_bytes(Vh, F), "error", "a vertex at 1e30 (binary STL)", r"absurd coordinates", "repair")
    add("all_1e30.off", off_bytes(V * 1e30, F), "error", "the whole sphere scaled by 1e30", r"absurd coordinates", "repair")
    # bad face indices
    Fm = F.copy()
    Fm[10, 2] = len(V) + 5
    add("missing_vertex.obj", obj_bytes(V, Fm), "error", "a face indexes a vertex past the end",
        r"missing vertex|references", "repair")
    add("missing_vertex.ply", ply_binary_bytes(V, Fm), "error", "PLY face indexes a missing vertex",
        r"missing vertex|cannot parse|vertices", "repair")
    add("missing_vertex.off", off_bytes(V, Fm), "error", "OFF face indexes a missing vertex",
        r"missing vertex", "repair")
    add("negative_index.obj", obj_bytes(V, F) + b"f -1 -2 -500\n", "error", "OBJ relative index before the first vertex",
        r"negative index -500 points before the first vertex", "repair")
    Fneg = F.copy()
    Fneg[0, 0] = -3
    add("negative_index.off", off_bytes(V, Fneg), "error", "OFF face with index -3",
        r"negative vertex index", "repair")
    add("negative_index.ply", ply_binary_bytes(V, Fneg), "error", "PLY face with index -3",
        r"negative|cannot parse|missing", "repair")
    add("zero_index.obj", obj_bytes(V, F, one_based=False), "error", "OBJ written 0-based",
        r"face index 0", "repair")
    # degenerate geometry
    tri_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    add("single_triangle.obj", obj_bytes(tri_v, [[0, 1, 2]]), "error", "one triangle (no volume)",
        r"zero volume|watertight|flat", "repair")
    add("point_cloud.ply", ply_ascii_bytes(V, np.zeros((0, 3), int)), "error", "vertices, 0 faces (PLY)",
        r"no faces|point cloud", "repair")
    add("point_cloud.obj", obj_bytes(V, np.zeros((0, 3), int)), "error", "vertices only (OBJ)",
        r"no faces|point cloud", "repair")
    Vf, Ff = flat_square()
    add("flat_square.obj", obj_bytes(Vf, Ff), "error", "a flat square (zero thickness)",
        r"flat|volume|watertight|solid|thin|extent", "repair")
    add("degenerate_faces.obj", obj_bytes(np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2]], float), [[0, 1, 2]] * 4),
        "error", "collinear vertices only", r"degenerate", "repair")
    # orientation and topology
    add("inside_out.obj", obj_bytes(V, F[:, ::-1]), "ok", "icosphere wound inward",
        inside=inside, outside=outside)
    add("inside_out_box.stl", stl_binary_bytes(Vb, Fb[:, ::-1]), "ok", "box wound inward (binary STL)",
        inside=inside, outside=(0.0, 0.0, 1.05))
    Vt, Ft, centroids = disjoint_tetrahedra(10)
    add("components_1000.obj", obj_bytes(Vt, Ft), "either", "1000 disjoint tetrahedra",
        r"component|budget|watertight|thin", None, inside=tuple(float(c) for c in centroids[555]),
        outside=(0.8, 0.8, 0.8))
    add("duplicate_opposite.obj", obj_bytes(V, np.vstack([F, F[:, ::-1]])), "ok",
        "closed sphere + every face reversed", inside=inside, outside=outside)
    # budgets
    add("over_budget_estimate.obj", obj_bytes(V, F), "error", "sdf.mem_budget_mb = 16 (limits.mem_mb = 4096)",
        r"estimated \d+ MB exceeds the memory budget 16 MB", "sdf",
        overrides={"sdf": {"mem_budget_mb": 16}, "limits": {"mem_mb": 4096}})
    add("over_budget_tiny.obj", obj_bytes(V, F), "error", "sdf.mem_budget_mb = 16 (also the stage RSS limit)",
        r"exceeded the memory limit of 16 MB|estimated \d+ MB exceeds the memory budget 16 MB", None,
        overrides={"sdf": {"mem_budget_mb": 16}})
    add("over_budget_resolution.obj", obj_bytes(V, F), "error", "sdf.resolution = 4096, default budget",
        r"estimated \d+ MB exceeds the memory budget \d+ MB at resolution 4096", "sdf",
        overrides={"sdf": {"resolution": 4096}})
    # a control last: nothing before it broke the batch
    add("control_end.ply", ply_binary_bytes(V, F), "ok", "valid binary PLY sphere (control, last)",
        inside=inside, outside=outside)
    return cases


# ---- running and judging --------------------------------------------------------------------


def case_config(case: Case) -> dict[str, Any]:
    from sdfbake.pipeline.config import _merge, load_config

    return load_config(None, _merge(BASE_OVERRIDES, case.overrides)).to_dict()


def run_case(case: Case, root: Path) -> dict[str, Any]:
    """Write the case's file under ``root/src`` and run the chain into ``root/out/<stem>``."""
    from sdfbake.pipeline.stages import run_chain

    src = root / "src" / case.name
    src.parent.mkdir(parents=True, exist_ok=True)
    src.write_bytes(case.data)
    mesh_dir = root / "out" / case.name.replace(".", "_")
    t0 = time.perf_counter()
    status = run_chain(case.name, str(src), mesh_dir, case_config(case), "tile", 1)
    seconds = time.perf_counter() - t0
    error = None
    if (mesh_dir / "error.json").exists():
        error = json.loads((mesh_dir / "error.json").read_text())
    return {"case": case, "src": src, "dir": mesh_dir, "status": status, "seconds": seconds, "error": error}


def _signed_volume(path: Path) -> float:
    from sdfbake.pipeline.meshio import load_mesh

    V, F = load_mesh(path)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def check_case(result: dict[str, Any]) -> list[str]:
    """How the case ended against what it must do: [] when right, else the problems."""
    case: Case = result["case"]
    d: Path = result["dir"]
    status, error = result["status"], result["error"]
    problems: list[str] = []
    if result["seconds"] > MAX_CASE_SECONDS:
        problems.append(f"took {result['seconds']:.0f} s (limit {MAX_CASE_SECONDS:.0f} s)")
    # never a temporary file, whatever happened
    temps = [p.relative_to(d).as_posix() for p in d.rglob(".*")]
    if temps:
        problems.append(f"temporary files left: {temps}")
    if status["status"] == "ok":
        if case.expect == "error":
            problems.append("baked, but it must fail")
            return problems
        if error is not None:
            problems.append("ok status but an error.json")
        problems += _check_grid(case, d)
    else:
        if case.expect == "ok":
            problems.append(f"failed, but it must bake: {error and error.get('message')}")
        problems += _check_error(case, result)
    return problems


def _check_grid(case: Case, d: Path) -> list[str]:
    from sdfbake.pipeline.grid import load_grid

    problems = []
    grid = load_grid(d / "sdf.safetensors")  # verifies the checksum and the structure
    lo, hi = grid.bounds
    centre = (lo + hi) / 2
    pts = [p for p in (case.inside, case.outside) if p is not None]
    values = grid.sample(np.array(pts, dtype=np.float64)) if pts else []
    if case.inside is not None and not values[0] < 0:
        problems.append(f"sign at the inside point {case.inside} is {values[0]:+.4g}, must be < 0")
    if case.outside is not None and not values[-1] > 0:
        problems.append(f"sign at the outside point {case.outside} is {values[-1]:+.4g}, must be > 0")
    corner = grid.sample(np.array([lo + 1e-6 * (hi - lo)]))[0]
    if not corner > 0:
        problems.append(f"the domain corner is inside ({corner:+.4g}); centre {centre.tolist()}")
    if _signed_volume(d / "repaired.ply") <= 0:
        problems.append("repaired mesh is not wound outward (signed volume <= 0)")
    for name in ("bake.json", "sdf.safetensors", "repair.json"):
        if not (d / name).exists():
            problems.append(f"{name} missing")
    if (d / "sdf_exact.npz").exists():
        problems.append("sdf_exact.npz (the temporary hand-over) left behind")
    return problems


def _check_error(case: Case, result: dict[str, Any]) -> list[str]:
    problems = []
    d: Path = result["dir"]
    error = result["error"]
    if error is None:
        return ["failed without error.json"]
    msg = str(error.get("message", ""))
    if case.name not in msg:
        problems.append(f"message does not name the file: {msg!r}")
    if "Traceback" in msg or re.search(r'File ".*", line \d+', msg):
        problems.append("traceback text in the message")
    if error.get("problem") == "internal error":
        problems.append(f"an internal error, not a clear one: {msg!r}")
    if case.reason and not re.search(case.reason, msg, re.IGNORECASE):
        problems.append(f"message {msg!r} does not match /{case.reason}/")
    failed = result["status"].get("stage")
    if case.stage and failed != case.stage:
        problems.append(f"failed in stage {failed!r}, expected {case.stage!r}")
    # only error.json, logs/ and complete outputs of the stages before the failed one
    allowed = set(FAILURE_LEFTOVERS)
    order = list(STAGE_OUTPUTS)
    for stage in order[: order.index(failed)] if failed in order else []:
        allowed |= STAGE_OUTPUTS[stage]
    left = {p.name for p in d.iterdir()} - allowed - {"provenance"}
    if left:
        problems.append(f"half-written outputs left: {sorted(left)}")
    records = d / "provenance"
    if records.exists():
        done = {p.stem for p in records.iterdir()}
        if failed in done or not done <= set(order[: order.index(failed)] if failed in order else []):
            problems.append(f"provenance records of unfinished stages left: {sorted(done)}")
    return problems


def outcome(result: dict[str, Any]) -> str:
    """One word for the table: ok, or the failed stage."""
    st = result["status"]
    return "ok" if st["status"] == "ok" else f"error ({st.get('stage')})"
