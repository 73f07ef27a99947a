"""Stage 1, repair: any triangle mesh → a surface in the canonical frame (the unit cube, with a
margin) whose inside the sdf stage can tell from its outside.

Pure core: :func:`mesh_stats`, :func:`winding_ambiguity`,
:func:`repair` (arrays + config → arrays + :class:`RepairReport`). Thin adapter:
:func:`repair_file` (file → ``repaired.ply`` + ``repair.json``). The paths, cheapest first
(``RepairReport.path``):

- ``clean``: pymeshlab cleaning gives a watertight, manifold, outward-oriented surface. Before
  it, faces on the same three vertices wound opposite ways (an internal wall between two solids
  glued face to face) are removed in pairs (:func:`cancel_opposite_faces`).
- ``winding``: cleaning leaves boundary edges (holes, rims, non-manifold cuts), but the
  generalized winding number of the cleaned mesh separates inside from outside clearly: at
  least ``repair.winding_min_clear`` of the probe points ``repair.winding_probe_distance`` off
  the surface have ``w < 0.2`` or ``w > 0.8``. The cleaned mesh is the output, every triangle
  of it kept; the sdf stage signs it by the winding number (docs/BAKE.md), which closes small
  holes where a person would.
- ``tetwild``: the winding number is ambiguous (an open sheet, a mesh that is mostly holes):
  fTetWild (pytetwild) wraps the mesh in a separate process that a wall-clock limit can kill,
  and the boundary of its tet mesh is cleaned again. Slow (tens of seconds), and it coarsens.
- ``open``: with ``sdf.open_surfaces: shell``, a mesh that encloses no volume (flat, or open
  with an ambiguous winding number, judged before any hole is closed so that a small sheet's
  rim is not capped) is kept as cleaned; the sdf stage bakes it as a thin shell.

Self-intersections are not searched for: the winding-number sign of the bake is right on
them (2 inside two overlapping shells counts as inside), so none needs a wrap.
"""

from __future__ import annotations

import dataclasses
import logging
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sdfbake.pipeline.atomic import sha256_file, write_json
from sdfbake.pipeline.config import RepairConfig
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.frames import canonical_transform, world_from_canonical
from sdfbake.pipeline.meshio import load_mesh, save_ply

log = logging.getLogger(__name__)

STAGE = "repair"
CLEAR_LOW, CLEAR_HIGH = 0.2, 0.8  # a winding number whose fraction is outside [0.2, 0.8] is clear
FLAT_RATIO = 1e-9  # smallest / largest principal extent below this: the mesh lies in a plane
MIN_VOLUME = 1e-9  # canonical units³ (the unit cube has volume 1)


# --- statistics ---------------------------------------------------------------------------------


def _half_edges(F: np.ndarray) -> np.ndarray:
    """F (m, 3) → directed half-edges (3m, 2); half-edge 3f + k runs F[f, k] → F[f, k + 1]."""
    return np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2)


def _corner_fans(F: np.ndarray, H: np.ndarray, order: np.ndarray, start: np.ndarray,
                 count: np.ndarray, n: int) -> np.ndarray:
    """Number of separate face fans around each vertex (n,): 1 for a manifold vertex.

    Corners (3m nodes, corner 3f + k is F[f, k]) are joined across each manifold edge; the fans
    of a vertex are the connected groups of its corners. ``order`` sorts the half-edges H by
    undirected edge; each edge's run starts at ``start`` and is ``count`` long (:func:`_edge_runs`).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m3 = len(H)
    pair = start[count == 2]
    h1, h2 = order[pair], order[pair + 1]  # the two half-edges of each manifold edge
    nxt = np.where(
        np.arange(m3) % 3 == 2, np.arange(m3) - 2, np.arange(m3) + 1
    )  # corner of H[:, 1]
    # the corner at the edge's smaller vertex in face 1 joins the same vertex's corner in face 2
    lo1 = np.where(H[h1, 0] < H[h1, 1], h1, nxt[h1])
    hi1 = np.where(H[h1, 0] < H[h1, 1], nxt[h1], h1)
    lo2 = np.where(H[h2, 0] < H[h2, 1], h2, nxt[h2])
    hi2 = np.where(H[h2, 0] < H[h2, 1], nxt[h2], h2)
    rows, cols = np.concatenate([lo1, hi1]), np.concatenate([lo2, hi2])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(m3, m3))
    n_labels, label = connected_components(graph, directed=False)
    vertex_label = np.unique(F.reshape(-1).astype(np.int64) * n_labels + label)  # one per fan
    return np.bincount(vertex_label // n_labels, minlength=n)


def _edge_runs(key: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One sort of the half-edges' undirected edge keys: (order, start, count, inverse) —
    ``key[order]`` is sorted, edge e's half-edges are ``order[start[e] : start[e] + count[e]]``,
    and half-edge i belongs to edge ``inverse[i]`` (what ``np.unique`` returns, sorted once)."""
    order = np.argsort(key, kind="stable")
    ks = key[order]
    first = np.ones(len(ks), bool)
    first[1:] = ks[1:] != ks[:-1]
    start = np.flatnonzero(first)
    count = np.diff(np.append(start, len(ks)))
    inverse = np.empty(len(ks), np.int64)
    inverse[order] = np.cumsum(first) - 1
    return order, start, count, inverse


def mesh_stats(V: np.ndarray, F: np.ndarray) -> dict[str, Any]:
    """Topology and geometry of V (n, 3) float, F (m, 3) int: counts, manifoldness,
    orientation, signed volume (divergence theorem), area, bbox. Vectorised."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    V = np.asarray(V, dtype=np.float64).reshape(-1, 3)
    F = np.asarray(F, dtype=np.int64).reshape(-1, 3)
    n, m = len(V), len(F)
    H = _half_edges(F)  # (3m, 2)
    lo, hi = H.min(axis=1), H.max(axis=1)
    key = lo * max(n, 1) + hi  # one int64 per undirected edge
    order, start, count, inverse = _edge_runs(key)
    loops = np.bincount(inverse, weights=(lo == hi), minlength=len(start)) > 0  # edges a→a
    forward = np.bincount(inverse, weights=(H[:, 0] < H[:, 1]), minlength=len(start))
    manifold = (count == 2) & ~loops
    # a manifold edge is consistently oriented when its two faces traverse it in opposite ways
    orientation_consistent = bool(np.all(forward[manifold] == 1))
    boundary = int(np.sum((count == 1) & ~loops))
    non_manifold_edges = int(np.sum((count > 2) & ~loops))

    fans = _corner_fans(F, H, order, start, count, n) if m else np.zeros(n, np.int64)
    referenced = np.bincount(F.reshape(-1), minlength=n) > 0
    graph = coo_matrix((np.ones(len(H), np.int8), (H[:, 0], H[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    components = len(np.unique(comp[referenced]))

    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]  # (m, 3) each
    cross = np.cross(v1 - v0, v2 - v0)  # (m, 3), twice the area-weighted normal
    twice_area = np.linalg.norm(cross, axis=1)
    bbox = [V.min(axis=0).tolist(), V.max(axis=0).tolist()] if n else [[0.0] * 3, [0.0] * 3]
    diag = float(np.linalg.norm(np.subtract(bbox[1], bbox[0])))
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])
    degenerate = repeated | (twice_area <= 1e-12 * diag * diag)
    return {
        "vertices": n,
        "faces": m,
        "boundary_edges": boundary,
        "non_manifold_edges": non_manifold_edges,
        "non_manifold_vertices": int(np.sum(fans > 1)),
        "components": components,
        "degenerate_faces": int(degenerate.sum()),
        "orientation_consistent": orientation_consistent,
        "watertight": bool(m > 0 and boundary == 0 and non_manifold_edges == 0),
        "volume": float(np.einsum("ij,ij->", v0, cross) / 6.0),
        "area": float(twice_area.sum() / 2.0),
        "bbox": bbox,
    }


def is_closed_manifold(stats: dict[str, Any]) -> bool:
    """What the stage promises: watertight, manifold at every vertex, coherently oriented."""
    return bool(
        stats["watertight"]
        and stats["non_manifold_vertices"] == 0
        and stats["orientation_consistent"]
    )


# --- canonical frame ----------------------------------------------------------------------------


# --- report -------------------------------------------------------------------------------------


@dataclass
class RepairReport:
    path: str  # "clean", "winding", "tetwild" or "open": which route produced the output
    reason: str  # why that route
    before: dict[str, Any]  # mesh_stats of the input, world frame
    after: dict[str, Any]  # mesh_stats of the output, canonical frame
    scale: float
    translation: list[float]
    world_from_canonical: list[list[float]]
    after_clean: dict[str, Any] | None = None  # when tetwild ran: what cleaning alone gave
    flipped_components: int = 0
    internal_wall_faces: int = 0  # faces removed in coincident opposite pairs (cancel_opposite_faces)
    timings: dict[str, float] = field(default_factory=dict)  # seconds
    winding: dict[str, Any] | None = None  # the ambiguity measured (winding_ambiguity), if it ran

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# --- cleaning -----------------------------------------------------------------------------------


def cancel_opposite_faces(F: np.ndarray) -> tuple[np.ndarray, int]:
    """Remove the pairs of faces of F (m, 3) on the same three vertices wound opposite ways;
    returns (F (k, 3), number of faces removed).

    Such a pair is a wall of zero thickness — two solids glued face to face, each closed, give
    their shared face once each way. Its two winding numbers cancel exactly, so removing both
    leaves the union's boundary, closed and manifold. Removing one of them (pymeshlab's
    duplicate-face filter does) leaves a wall inside the solid with three faces on each of its
    edges, which no later filter can turn back into the union. Faces repeated the same way are
    left to that filter: one copy of them is the surface.
    """
    if len(F) == 0:
        return F, 0
    key = np.sort(F, axis=1)
    # +1 when F's cyclic order is an even permutation of the sorted one (a rotation of it)
    even = np.any([np.all(np.roll(F, r, axis=1) == key, axis=1) for r in range(3)], axis=0)
    sign = np.where(even, 1, -1)
    _, group = np.unique(key, axis=0, return_inverse=True)
    group = group.reshape(-1)
    order = np.lexsort((sign, group))  # by group, the reversed copies first
    g, sg = group[order], sign[order]
    n_neg = np.bincount(group, weights=sign < 0).astype(np.int64)
    n_pos = np.bincount(group, weights=sign > 0).astype(np.int64)
    pairs = np.minimum(n_neg, n_pos)
    start = np.searchsorted(g, np.arange(len(n_neg)))  # first of each group in `order`
    rank = np.arange(len(F)) - start[g]  # position in the group: reversed copies 0 … n_neg − 1
    rank_pos = rank - n_neg[g]  # same-way copies 0 … n_pos − 1
    drop_sorted = np.where(sg < 0, rank < pairs[g], rank_pos < pairs[g])
    keep = np.ones(len(F), bool)
    keep[order[drop_sorted]] = False
    return F[keep], int((~keep).sum())




def _pymeshlab_clean(
    V: np.ndarray, F: np.ndarray, cfg: RepairConfig, weld: bool = True,
    counts: dict[str, int] | None = None, walls: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Weld (unless ``weld`` is False: tetwild's split vertices must stay apart), remove
    internal walls (:func:`cancel_opposite_faces`; not with ``walls`` False: a shell keeps one
    side of a double-sided sheet), drop duplicate/null faces and unreferenced
    vertices, cut non-manifold edges and vertices, close holes of up to ``cfg.max_hole_edges``
    edges, orient coherently (patches of flipped faces are turned back). ``counts`` gets
    ``internal_wall_faces``: the faces removed in opposite pairs."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F.astype(np.int32)))
    if weld:
        ms.meshing_merge_close_vertices(
            threshold=pymeshlab.PercentageValue(100.0 * cfg.merge_tolerance)
        )
    welded = ms.current_mesh()
    kept, cancelled = cancel_opposite_faces(welded.face_matrix().astype(np.int64)) if walls else (None, 0)
    if counts is not None:
        counts["internal_wall_faces"] = cancelled
    if cancelled:
        log.info("removed %d coincident faces wound opposite ways (internal walls)", cancelled)
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=welded.vertex_matrix().copy(),
                                   face_matrix=kept.astype(np.int32)))
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    for _ in range(2):  # cutting non-manifold edges can leave non-manifold vertices behind
        ms.meshing_repair_non_manifold_edges(method="Remove Faces")
        ms.meshing_repair_non_manifold_vertices()
        ms.meshing_remove_unreferenced_vertices()
    if ms.current_mesh().face_number():
        try:
            ms.meshing_close_holes(maxholesize=int(cfg.max_hole_edges), selfintersection=False)
        except pymeshlab.PyMeshLabException as exc:  # refuses non-manifold input; tetwild follows
            log.info("close holes skipped: %s", exc)
        ms.meshing_re_orient_faces_coherently()
    m = ms.current_mesh()
    return m.vertex_matrix().copy(), m.face_matrix().astype(np.int64)


def orient_outward(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, int]:
    """Flip every connected component of F (m, 3) whose signed volume is negative; returns
    (F (m, 3), number of components flipped). Assumes each component is coherently oriented."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(F) == 0:
        return F, 0
    H = _half_edges(F)
    graph = coo_matrix((np.ones(len(H), np.int8), (H[:, 0], H[:, 1])), shape=(len(V), len(V)))
    ncomp, comp = connected_components(graph, directed=False)
    face_comp = comp[F[:, 0]]  # (m,)
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    six_vol = np.einsum("ij,ij->i", v0, np.cross(v1 - v0, v2 - v0))  # per face, about the origin
    comp_vol = np.bincount(face_comp, weights=six_vol, minlength=ncomp)
    flip = comp_vol[face_comp] < 0
    F = F.copy()
    F[flip] = F[flip][:, ::-1]
    return F, int(np.sum(comp_vol < 0))


# --- winding-number ambiguity -------------------------------------------------------------------


def winding_ambiguity(
    V: np.ndarray, F: np.ndarray, distance: float, probes: int, seed: int = 0
) -> dict[str, Any]:
    """How clearly the generalized winding number of V (n, 3), F (m, 3) tells inside from
    outside a few voxels off the surface.

    ``probes`` points area-uniform on the mesh, half moved ``distance`` (the mesh's units) along
    their face's unit normal and half against it, are asked for the winding number (the bake's
    tree, ``_core.winding_number`` at β = 2: error ≲ 0.06, far below the thresholds). A probe is
    *ambiguous* when the fractional part of ``w`` is in ``[0.2, 0.8]`` (``0.2 ≤ w ≤ 0.8`` on a
    mesh that bounds one solid; w = 2 where two shells overlap is clear, and so is −1): near a
    hole wider than the probe distance, on either side of an open sheet (w ≈ ±½), or next to a
    patch that cleaning could not orient. Seeded: the same mesh gives the same answer.

    Returns ``{"probes", "probe_distance", "ambiguous", "ambiguous_fraction", "clear_fraction",
    "seconds"}``.
    """
    from sdfbake.renderer import _core

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    tri = V[F]  # (m, 3, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (m, 3)
    area = np.linalg.norm(cross, axis=1)
    if not area.sum() > 0:
        return {"probes": 0, "probe_distance": float(distance), "ambiguous": 0,
                "ambiguous_fraction": 1.0, "clear_fraction": 0.0, "seconds": 0.0}  # fmt: skip
    face = rng.choice(len(F), size=probes, p=area / area.sum())
    r1, r2 = rng.random(probes), rng.random(probes)
    s = np.sqrt(r1)
    t = tri[face]
    on = (1 - s)[:, None] * t[:, 0] + (s * (1 - r2))[:, None] * t[:, 1] + (s * r2)[:, None] * t[:, 2]
    normal = cross[face] / np.maximum(area[face], 1e-300)[:, None]
    side = np.where(np.arange(probes) % 2 == 0, 1.0, -1.0)[:, None]
    P = np.ascontiguousarray(on + side * distance * normal)  # (probes, 3)
    w = _core.winding_number(
        np.ascontiguousarray(V, np.float64), np.ascontiguousarray(F, np.int64), P, 2.0
    )
    frac = w - np.floor(w)  # 2 inside two overlapping shells, −1 behind an inverted one: clear
    ambiguous = int(np.sum((frac >= CLEAR_LOW) & (frac <= CLEAR_HIGH)))
    return {
        "probes": int(probes), "probe_distance": float(distance), "ambiguous": ambiguous,
        "ambiguous_fraction": ambiguous / probes, "clear_fraction": 1.0 - ambiguous / probes,
        "seconds": time.perf_counter() - t0,
    }  # fmt: skip


# --- tetwild, in a child process ----------------------------------------------------------------

_TETWILD_CHILD = """
import sys, numpy as np, pytetwild
d = np.load(sys.argv[1])
V, T = pytetwild.tetrahedralize(
    d["V"], d["F"].astype(np.int32), edge_length_fac=float(d["edge"]), quiet=True
)
np.savez(sys.argv[2], V=np.asarray(V, np.float64), T=np.asarray(T, np.int64))
"""


def split_tet_vertices(V: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Give each vertex one copy per group of its tets joined through shared faces, so solids
    that touch only at an edge or a vertex come apart and their boundary is manifold.
    V (n, 3), T (t, 4) → V' (n', 3) (copies repeat coordinates), T' (t, 4)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    local = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])  # the 4 faces, by local corner
    corner = (4 * np.arange(len(T)))[:, None, None] + local[None]  # (t, 4, 3) corner ids
    verts = T[:, local]  # (t, 4, 3)
    order = np.argsort(verts, axis=2)  # sort each face's vertices, carrying its corners along
    key_v = np.take_along_axis(verts, order, axis=2).reshape(-1, 3)
    key_c = np.take_along_axis(corner, order, axis=2).reshape(-1, 3)
    _, inverse, count = np.unique(key_v, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    shared = np.flatnonzero(count[inverse] == 2)
    shared = shared[np.argsort(inverse[shared], kind="stable")].reshape(-1, 2)  # face pairs
    rows, cols = key_c[shared[:, 0]].reshape(-1), key_c[shared[:, 1]].reshape(-1)
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(4 * len(T),) * 2)
    _, label = connected_components(graph, directed=False)
    pairs, new_id = np.unique(np.stack([T.reshape(-1), label], axis=1), axis=0, return_inverse=True)
    return V[pairs[:, 0]], new_id.reshape(-1, 4)


def tet_boundary(V: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Boundary triangles (k, 3) of a tet mesh V (n, 3), T (t, 4): the tet faces that appear
    once, wound so their normals point out of their tet."""
    if len(T) == 0:
        return np.empty((0, 3), np.int64)
    T = T.copy()
    p0, p1, p2, p3 = (V[T[:, i]] for i in range(4))
    negative = np.einsum("ij,ij->i", np.cross(p1 - p0, p2 - p0), p3 - p0) < 0
    T[negative] = T[negative][:, [1, 0, 2, 3]]  # every tet positively oriented
    faces = T[:, [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]].reshape(-1, 3)  # outward per tet
    _, inverse, count = np.unique(
        np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True
    )
    return faces[count[inverse.reshape(-1)] == 1]


def run_tetwild(
    V: np.ndarray, F: np.ndarray, cfg: RepairConfig, path: str
) -> tuple[np.ndarray, np.ndarray]:
    """fTetWild wrap of V (n, 3), F (m, 3) in a child process killed after
    ``cfg.tetwild_timeout_s``; returns the boundary surface (V (k, 3), F (l, 3))."""
    with tempfile.TemporaryDirectory(prefix="sdfbake-tetwild-") as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(src, V=V, F=F, edge=cfg.tetwild_edge_length)
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _TETWILD_CHILD, str(src), str(dst)],
                capture_output=True, text=True, timeout=cfg.tetwild_timeout_s,
                cwd=tmp,  # fTetWild leaves scratch files in its working folder
            )  # fmt: skip
        except subprocess.TimeoutExpired:
            raise BakeError(
                path, STAGE, f"tetwild timed out after {cfg.tetwild_timeout_s:g} s",
                "raise repair.tetwild_timeout_s or repair.tetwild_edge_length",
            ) from None  # fmt: skip
        if proc.returncode != 0 or not dst.exists():
            last = (proc.stderr or "").strip().splitlines()[-1:]
            raise BakeError(path, STAGE, f"tetwild failed: {last[0] if last else proc.returncode}")
        out = np.load(dst)
        TV, T = split_tet_vertices(out["V"], out["T"])
    BF = tet_boundary(TV, T)
    used = np.unique(BF)
    remap = np.full(len(TV), -1, np.int64)
    remap[used] = np.arange(len(used))
    return TV[used], remap[BF]


# --- the stage ----------------------------------------------------------------------------------


SHELL_HINT = "set sdf.open_surfaces: shell to bake it as a thin solid"


def _is_flat(V: np.ndarray) -> bool:
    """A mesh without thickness in some direction cannot enclose a volume."""
    centred = V - V.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False) if len(V) >= 3 else np.zeros(3)
    return bool(len(sv) < 3 or not sv[0] > 0 or sv[2] <= FLAT_RATIO * sv[0])


def _clean_and_orient(
    V: np.ndarray, F: np.ndarray, cfg: RepairConfig, weld: bool = True,
    counts: dict[str, int] | None = None, walls: bool = True,
) -> tuple[np.ndarray, np.ndarray, int]:
    V2, F2 = _pymeshlab_clean(V, F, cfg, weld, counts, walls)
    F2, flipped = orient_outward(V2, F2)
    return V2, F2, flipped


def _clean_open(
    V: np.ndarray, F: np.ndarray, cfg: RepairConfig, timings: dict[str, float]
) -> tuple[np.ndarray, np.ndarray, int]:
    """Cleaning for a shell bake: no hole is closed (a sheet's rim is not a hole; a cap over it
    would double the sheet), and a sheet given once each way keeps one of its sides (its two
    would cancel as an internal wall)."""
    t = time.perf_counter()
    out = _clean_and_orient(V, F, dataclasses.replace(cfg, max_hole_edges=0), walls=False)
    timings["clean_open_s"] = time.perf_counter() - t
    return out


def _open_sheet(
    V: np.ndarray, F: np.ndarray, cfg: RepairConfig, timings: dict[str, float]
) -> tuple[tuple[np.ndarray, np.ndarray, int], dict[str, Any], dict[str, Any]] | None:
    """For a shell bake, before any hole is closed: is the mesh an open surface (a sheet, a
    leaf, a single-sided wall)? Cleaned without closing holes (:func:`_clean_open`), it has a
    boundary and its winding number is ambiguous (:func:`winding_ambiguity` below
    ``repair.winding_min_clear``): then it is returned (the cleaned mesh, its stats, the
    ambiguity) to be baked as it is. None for a solid, with or without holes: closing a small
    sheet's rim as a hole would bake the sheet and its cap as a solid."""
    V2, F2, flipped = _clean_open(V, F, cfg, timings)
    stats = mesh_stats(V2, F2)
    if not len(F2) or stats["boundary_edges"] == 0:
        return None
    winding = winding_ambiguity(V2, F2, cfg.winding_probe_distance, cfg.winding_probes)
    winding["min_clear"] = float(cfg.winding_min_clear)
    timings["winding_s"] = winding["seconds"]
    if winding["clear_fraction"] >= cfg.winding_min_clear:
        return None
    return (V2, F2, flipped), stats, winding


def _tetwild_route(
    V: np.ndarray, F: np.ndarray, cfg: RepairConfig, path: str, timings: dict[str, float]
) -> tuple[np.ndarray, np.ndarray, int]:
    """tetwild wrap then a second cleaning (without welding: the split copies stay apart)."""
    t = time.perf_counter()
    TV, TF = run_tetwild(V, F, cfg, path)
    timings["tetwild_s"] = time.perf_counter() - t
    t = time.perf_counter()
    out = _clean_and_orient(TV, TF, cfg, weld=False) if len(TF) else (TV, TF, 0)
    timings["clean2_s"] = time.perf_counter() - t
    return out


def repair(
    V: np.ndarray,
    F: np.ndarray,
    cfg: RepairConfig,
    path: str = "<mesh>",
    open_surfaces: str = "refuse",
) -> tuple[np.ndarray, np.ndarray, RepairReport]:
    """Repair V (n, 3) float64, F (m, 3) int64 into the canonical frame. Returns the repaired
    V2 (k, 3) float64 (canonical), F2 (l, 3) int64 and a :class:`RepairReport` whose ``path``
    says which route produced them (module docstring).

    ``open_surfaces`` is ``sdf.open_surfaces``: ``"refuse"`` raises :class:`BakeError` for a
    mesh that encloses no volume (fTetWild first, where it is on and the mesh is not flat);
    ``"shell"`` returns such a mesh as cleaned, with ``path == "open"``.
    """
    t0 = time.perf_counter()
    V = np.asarray(V, dtype=np.float64).reshape(-1, 3)
    F = np.asarray(F, dtype=np.int64).reshape(-1, 3)
    shell = open_surfaces == "shell"
    before = mesh_stats(V, F)
    flat = _is_flat(V[np.unique(F)] if len(F) else V)
    if flat and not shell:
        raise BakeError(path, STAGE, "flat: zero volume (all vertices lie in one plane or line)",
                        SHELL_HINT)  # fmt: skip
    scale, translation = canonical_transform(V, cfg.padding)
    Vc = V * scale + translation  # (n, 3) canonical
    timings: dict[str, float] = {"stats_s": time.perf_counter() - t0}

    sheet = _open_sheet(Vc, F, cfg, timings) if shell and not flat else None
    t = time.perf_counter()
    counts: dict[str, int] = {}
    V2, F2, flipped = _clean_and_orient(Vc, F, cfg, counts=counts)
    timings["clean_s"] = time.perf_counter() - t
    after = mesh_stats(V2, F2)
    walls = counts.get("internal_wall_faces", 0)
    route, reason, after_clean, winding = (
        "clean", "pymeshlab cleaning gave a closed, oriented manifold", None, None,
    )  # fmt: skip
    if walls:
        reason += f" ({walls} faces of internal walls removed: coincident pairs wound opposite ways)"
    if flat:
        route, reason = "open", "flat: all vertices lie in one plane or line; baked as a shell"
        V2, F2, flipped = _clean_open(Vc, F, cfg, timings)
        after = mesh_stats(V2, F2)
    elif sheet is not None:
        (V2, F2, flipped), after, winding = sheet
        route = "open"
        reason = (f"open: cleaned without closing holes it has {_describe(after)}, and the winding "
                  f"number is clear at only {100 * winding['clear_fraction']:.2f} % of "
                  f"{winding['probes']} probes {cfg.winding_probe_distance:g} off it (needs "
                  f"{100 * cfg.winding_min_clear:g} %); baked as a shell")
    elif not is_closed_manifold(after):
        problem = _describe(after)
        if cfg.winding and len(F2):
            winding = winding_ambiguity(V2, F2, cfg.winding_probe_distance, cfg.winding_probes)
            winding["min_clear"] = float(cfg.winding_min_clear)
            timings["winding_s"] = winding["seconds"]
        measured = (
            f"; the winding number is clear at {100 * winding['clear_fraction']:.2f} % of "
            f"{winding['probes']} probes {cfg.winding_probe_distance:g} off the surface "
            f"(needs {100 * cfg.winding_min_clear:g} %)" if winding else ""
        )
        if winding and winding["clear_fraction"] >= cfg.winding_min_clear:
            route, reason = "winding", f"cleaning left {problem}{measured}"
        elif shell:
            route, reason = "open", f"cleaning left {problem}{measured}; baked as a shell"
            V2, F2, flipped = _clean_open(Vc, F, cfg, timings)
            after = mesh_stats(V2, F2)
        elif not cfg.tetwild:
            raise BakeError(path, STAGE, f"not watertight after cleaning ({problem}{measured})",
                            f"enable repair.tetwild, or {SHELL_HINT}")  # fmt: skip
        else:
            log.info("%s: cleaning left %s%s; wrapping with tetwild", path, problem, measured)
            route, reason, after_clean = "tetwild", f"cleaning left {problem}{measured}", after
            # wrap the cleaned mesh unless cleaning removed everything
            src_V, src_F = (V2, F2) if len(F2) else (Vc, F)
            V2, F2, flipped = _tetwild_route(src_V, src_F, cfg, path, timings)
            after = mesh_stats(V2, F2)
            if len(F2) and not is_closed_manifold(after):
                raise BakeError(path, STAGE,
                                f"not watertight even after tetwild ({_describe(after)})")  # fmt: skip
    if len(F2) == 0:
        raise BakeError(path, STAGE, "repair removed every face (nothing solid left)")
    if route != "open" and after["volume"] < MIN_VOLUME:
        raise BakeError(path, STAGE, f"flat: zero volume after repair ({after['volume']:.3g})",
                        SHELL_HINT)  # fmt: skip
    timings["total_s"] = time.perf_counter() - t0
    report = RepairReport(
        path=route, reason=reason, before=before, after=after, after_clean=after_clean,
        scale=float(scale), translation=[float(x) for x in translation],
        world_from_canonical=world_from_canonical(scale, translation).tolist(),
        flipped_components=flipped, internal_wall_faces=walls, timings=timings, winding=winding,
    )  # fmt: skip
    log.info("%s: repaired via %s in %.2fs: %d → %d faces", path, route, timings["total_s"],
             len(F), len(F2))  # fmt: skip
    return V2, F2, report


def _describe(stats: dict[str, Any]) -> str:
    parts = [
        f"{stats[k]} {k.replace('_', ' ')}"
        for k in ("boundary_edges", "non_manifold_edges", "non_manifold_vertices")
        if stats[k]
    ]
    if not stats["orientation_consistent"]:
        parts.append("inconsistent orientation")
    return ", ".join(parts) or "an empty mesh"


# --- file adapter -------------------------------------------------------------------------------


def repair_file(
    src: str | Path,
    out_ply: str | Path,
    out_json: str | Path,
    cfg: RepairConfig,
    open_surfaces: str = "refuse",
) -> RepairReport:
    """Load ``src``, repair it (``open_surfaces``: see :func:`repair`), write ``out_ply``
    (canonical frame) and ``out_json``, both atomically. On :class:`BakeError` nothing is
    written."""
    src = Path(src)
    log.info("repair %s", src)
    t = time.perf_counter()
    V, F = load_mesh(src)
    load_s = time.perf_counter() - t
    source_sha256 = sha256_file(src)
    V2, F2, report = repair(V, F, cfg, path=str(src), open_surfaces=open_surfaces)
    report.timings["load_s"] = load_s  # reading the file; total_s is the repair itself
    save_ply(out_ply, V2, F2)
    write_json(
        out_json,
        {
            "source": str(src),
            "source_sha256": source_sha256,
            "world_from_canonical": report.world_from_canonical,
            "report": report.to_dict(),
        },
    )
    return report
