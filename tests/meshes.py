"""Small analytic test meshes as numpy arrays: V (n, 3) float64, F (m, 3) int64, outward-wound.

Import them in any test: ``from meshes import icosphere, box_mesh`` (tests/ is on sys.path).
"""

from __future__ import annotations

import struct

import numpy as np


def icosphere(
    subdivisions: int = 2, radius: float = 1.0, center=(0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic sphere: 12 vertices and 20 faces, ×4 faces per subdivision; outward normals."""
    t = (1.0 + 5**0.5) / 2.0
    V = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=np.float64,
    )  # fmt: skip
    F = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64,
    )  # fmt: skip
    for _ in range(subdivisions):
        V, F = _subdivide(V, F)
    V = V / np.linalg.norm(V, axis=1, keepdims=True)
    return V * radius + np.asarray(center, dtype=np.float64), F


def _subdivide(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split each triangle into 4 through its edge midpoints (shared midpoints welded)."""
    edges = np.sort(F[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)  # (3m, 2)
    uniq, inverse = np.unique(edges, axis=0, return_inverse=True)
    mid = len(V) + inverse.reshape(-1, 3)  # (m, 3): midpoint of edges 01, 12, 20
    V = np.vstack([V, (V[uniq[:, 0]] + V[uniq[:, 1]]) / 2.0])
    a, b, c = F.T
    ab, bc, ca = mid.T
    F = np.concatenate(
        [np.stack(f, axis=1) for f in ([a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca])]
    )
    return V, F


def box_mesh(lo=(0.0, 0.0, 0.0), hi=(1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box: 8 vertices, 12 outward triangles; volume = prod(hi − lo)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64)
    V = lo + corners * (hi - lo)  # vertex index = 4i + 2j + k
    F = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # x = lo, x = hi
         [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # y = lo, y = hi
         [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],  # z = lo, z = hi
        dtype=np.int64,
    )  # fmt: skip
    return V, F


def notched_box(depth: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """An L-shaped prism: the box [0, 2]² × [0, depth] less the notch [1, 2]² × [0, depth].
    Its one concave feature is the edge x = y = 1 (a 90° inner corner); 12 vertices, 20
    outward triangles."""
    L = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], np.float64)  # CCW seen from +z
    V = np.concatenate([np.c_[L, np.zeros(6)], np.c_[L, np.full(6, depth)]])  # bottom 0–5, top 6–11
    fan = [[0, i, i + 1] for i in range(1, 5)]  # the L is star-shaped from vertex 0
    top = [[a + 6, b + 6, c + 6] for a, b, c in fan]
    bottom = [[a, c, b] for a, b, c in fan]
    sides = []
    for i in range(6):
        j = (i + 1) % 6
        sides += [[i, j, j + 6], [i, j + 6, i + 6]]
    return V, np.array(top + bottom + sides, np.int64)


def open_box() -> tuple[np.ndarray, np.ndarray]:
    """Unit box without its z = 1 lid: 10 faces, 4 boundary edges."""
    V, F = box_mesh()
    return V, F[:10]


def sphere_with_hole(subdivisions: int = 3, cap: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere without the faces whose centroid has z > cap (one hole around the pole)."""
    V, F = icosphere(subdivisions)
    keep = V[F].mean(axis=1)[:, 2] <= cap
    return V, F[keep]


def sphere_flipped(
    fraction: float = 0.2, subdivisions: int = 3, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere with a random ``fraction`` of its faces wound inward."""
    V, F = icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    flip = rng.random(len(F)) < fraction
    F = F.copy()
    F[flip] = F[flip][:, ::-1]
    return V, F


def triangle_soup(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same surface with every triangle owning its three corners (nothing welded)."""
    return V[F].reshape(-1, 3), np.arange(3 * len(F), dtype=np.int64).reshape(-1, 3)


def flat_square() -> tuple[np.ndarray, np.ndarray]:
    """A unit square in the z = 0 plane, two triangles: loadable, but encloses no volume."""
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float64)
    return V, np.array([[0, 1, 2], [0, 2, 3]], np.int64)


def punch_holes(V, F, diameters, unit: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Remove the faces whose centroid lies within d/2 · ``unit`` of a random vertex, for each
    diameter d of ``diameters``; the centres are more than 20 ``unit`` apart."""
    centroid = V[F].mean(axis=1)
    keep = np.ones(len(F), bool)
    centres = []
    while len(centres) < len(diameters):
        c = V[rng.integers(len(V))]
        if all(np.linalg.norm(c - o) > 20 * unit for o in centres):
            centres.append(c)
    for c, d in zip(centres, diameters, strict=True):
        keep &= np.linalg.norm(centroid - c, axis=1) > d / 2 * unit
    return V, F[keep]


def flip_patches(V, F, fraction: float, radius: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Flip the faces within ``radius`` of random face centroids until ``fraction`` of them are."""
    centroid = V[F].mean(axis=1)
    flip = np.zeros(len(F), bool)
    while flip.mean() < fraction:
        c = centroid[rng.integers(len(F))]
        flip |= np.linalg.norm(centroid - c, axis=1) < radius
    F = F.copy()
    F[flip] = F[flip][:, ::-1]
    return V, F


def double_wall() -> tuple[np.ndarray, np.ndarray]:
    """Two closed unit boxes side by side, welded: the face x = 1 twice, once each way (an
    internal wall of zero thickness); the solid is the box [0, 2] × [0, 1]²."""
    Va, Fa = box_mesh((0, 0, 0), (1, 1, 1))
    Vb, Fb = box_mesh((1, 0, 0), (2, 1, 1))
    V = np.vstack([Va, Vb])
    U, inverse = np.unique(V, axis=0, return_inverse=True)
    return U, inverse.reshape(-1)[np.vstack([Fa, Fb + len(Va)])]


def wavy_sheet(n: int = 80) -> tuple[np.ndarray, np.ndarray]:
    """An open sheet over [0, 1]², z = 0.08 sin(2πx) cos(πy): n² quads, 2 n² triangles."""
    x, y = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1), indexing="ij")
    V = np.c_[x.ravel(), y.ravel(), 0.08 * np.sin(2 * np.pi * x.ravel()) * np.cos(np.pi * y.ravel())]
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    F = np.concatenate([np.c_[a, a + n + 1, a + n + 2], np.c_[a, a + n + 2, a + 1]])
    return V, F


def write_obj(path, V: np.ndarray, F: np.ndarray):
    """Write V (n, 3), F (m, 3) as a plain OBJ (1-based faces); returns ``path``."""
    path.write_bytes(obj_bytes(V, F))
    return path


# ---- writers: V (n, 3) float, F (m, 3) int → file bytes ------------------------------------


def obj_bytes(V, F, one_based: bool = True) -> bytes:
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(V, float).tolist()]
    base = 1 if one_based else 0
    lines += ["f " + " ".join(str(i + base) for i in f) for f in np.asarray(F).tolist()]
    return ("\n".join(lines) + "\n").encode()


def off_bytes(V, F) -> bytes:
    lines = ["OFF", f"{len(V)} {len(F)} 0"] + [" ".join(map(repr, v)) for v in np.asarray(V, float).tolist()]
    lines += ["3 " + " ".join(map(str, f)) for f in np.asarray(F).tolist()]
    return ("\n".join(lines) + "\n").encode()


def ply_binary_bytes(V, F) -> bytes:
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    faces = np.empty(len(F), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"] = 3
    faces["idx"] = np.asarray(F).reshape(-1, 3)
    return header + np.asarray(V, "<f4").tobytes() + faces.tobytes()


def ply_ascii_bytes(V, F) -> bytes:
    header = (
        "ply\nformat ascii 1.0\n"
        f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    body = [" ".join(repr(c) for c in v) for v in np.asarray(V, float).tolist()]
    body += ["3 " + " ".join(map(str, f)) for f in np.asarray(F).tolist()]
    return (header + "\n".join(body) + "\n").encode()


def stl_binary_bytes(V, F) -> bytes:
    tris = np.asarray(V, "<f4")[np.asarray(F)]  # (m, 3, 3)
    rec = np.zeros(len(tris), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["v"] = tris
    return b"\0" * 80 + struct.pack("<I", len(tris)) + rec.tobytes()


def stl_ascii_bytes(V, F) -> bytes:
    out = ["solid hostile"]
    for tri in np.asarray(V, float)[np.asarray(F)].tolist():
        out += ["facet normal 0 0 0", "outer loop"] + [f"vertex {x!r} {y!r} {z!r}" for x, y, z in tri]
        out += ["endloop", "endfacet"]
    return ("\n".join(out + ["endsolid hostile"]) + "\n").encode()


# ---- meshes -----------------------------------------------------------------------------------

