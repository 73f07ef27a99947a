"""Exactness of the native bake against libigl: ≥ 1 M random band samples on five meshes.

Per mesh, the native engine's stored samples (canonical units, before quantization) with
|d| ≤ band are drawn at random (250 k a mesh by default) and compared with
- libigl's exact point–triangle distance (``point_mesh_squared_distance``): the largest
  difference, as a fraction of the bounding-box diagonal (target ≤ 1e-6);
- libigl's winding number for the side, at samples ≥ 0.5 voxel from the surface (target: no
  disagreement). libigl's exact ``winding_number`` costs O(faces) a point (minutes for 250 k
  points on the bunny), so its fast winding number (β = 2) decides where it is farther than
  0.25 from ½, and the exact one decides every other sample.

Meshes: pymeshlab's bunny and cow (repaired, 256³), the bunny with five holes of about three
voxels (256³), the bunny as an unwelded soup (256³), a sphere with a two-voxel hole (128³).
Results: bench/results/exact.json and bench/results/exact.md.

    .venv/bin/python bench/bench_exact.py [--samples 250000]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"


def cases():
    import sys

    from bench_bake import canonical

    sys.path.insert(0, str(HERE.parent / "tests"))
    from meshes import icosphere, triangle_soup

    V, F, _ = canonical("bunny")
    yield "bunny", V, F, 256
    Vc, Fc, _ = canonical("cow")
    yield "cow", Vc, Fc, 256
    rng = np.random.default_rng(1)
    centroids = V[F].mean(axis=1)
    keep = np.ones(len(F), bool)
    for c in centroids[rng.choice(len(F), 5, replace=False)]:
        keep &= np.linalg.norm(centroids - c, axis=1) > 1.5 / 256  # a hole ≈ 3 voxels across
    yield "bunny, 5 holes", V, F[keep], 256
    Vs, Fs = triangle_soup(V, F)
    yield "bunny, unwelded soup", Vs, Fs, 256
    Vh, Fh = icosphere(5, 0.35, (0.5, 0.5, 0.5))
    pole = np.array([0.5, 0.5, 0.85])
    Fh = Fh[np.linalg.norm(Vh[Fh].mean(axis=1) - pole, axis=1) > 1.0 / 128]
    yield "sphere, 2-voxel hole", Vh, Fh, 128


def measure(name, V, F, N, n_samples, rng) -> dict:
    import igl

    from sdfbake.pipeline.config import SdfConfig
    from sdfbake.pipeline.sdf import compute_sdf

    cfg = dataclasses.replace(SdfConfig(), resolution=N)
    t0 = time.perf_counter()
    sdf = compute_sdf(V, F, cfg)
    t_bake = time.perf_counter() - t0
    r = np.arange(9)
    local = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    vals = sdf.brick_values.reshape(-1).astype(np.float64)
    band = sdf.band_voxels / N
    idx = np.flatnonzero(np.abs(vals) <= band)
    pick = rng.choice(idx, min(n_samples, len(idx)), replace=False)
    brick, loc = np.divmod(pick, 729)
    p = (sdf.brick_coord[brick].astype(np.int64) * 8 + local[loc]) / N
    v = vals[pick]
    d = np.sqrt(igl.point_mesh_squared_distance(p, V, F)[0])
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    err = np.abs(np.abs(v) - d)
    clear = d >= 0.5 / N
    fwn = igl.FastWindingNumberBVH()
    fwn.init(V, F, 2)
    w = fwn.winding_number(np.ascontiguousarray(p[clear]), 2.0)
    unsure = np.abs(w - 0.5) < 0.25
    w[unsure] = igl.winding_number(V, F, np.ascontiguousarray(p[clear][unsure]))
    wrong = int(((v[clear] < 0) != (w > 0.5)).sum())
    return {
        "mesh": name, "faces": int(len(F)), "resolution": N, "bake_s": t_bake,
        "samples": int(len(pick)), "max_error_over_diagonal": float(err.max() / diag),
        "max_error_voxels": float(err.max() * N), "signs_checked": int(clear.sum()),
        "signs_exact_winding": int(unsure.sum()), "sign_disagreements": wrong,
        "boundary_edges": sdf.report["boundary_edges"],
        "bricks_sign_fallback": sdf.report["bricks_sign_fallback"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=250_000)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    for name, V, F, N in cases():
        rows.append(measure(name, V, F, N, a.samples, rng))
        print(json.dumps(rows[-1]), flush=True)
    total = sum(r["samples"] for r in rows)
    worst = max(r["max_error_over_diagonal"] for r in rows)
    wrong = sum(r["sign_disagreements"] for r in rows)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "exact.json").write_text(json.dumps(
        {"runs": rows, "samples": total, "max_error_over_diagonal": worst, "sign_disagreements": wrong,
         "targets": {"samples": 1_000_000, "max_error_over_diagonal": 1e-6, "sign_disagreements": 0}},
        indent=2) + "\n")
    lines = [
        f"{total} random stored samples with |d| ≤ band, native engine vs libigl.",
        "",
        "| mesh | faces | N | samples | max \\|native − libigl\\| / diagonal (voxels) | signs checked "
        "(≥ 0.5 voxel) | of them by the exact winding number | disagreements | boundary edges "
        "| bricks signed per sample |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['mesh']} | {r['faces']} | {r['resolution']} | {r['samples']} | "
                     f"{r['max_error_over_diagonal']:.2e} ({r['max_error_voxels']:.1e}) | {r['signs_checked']} | "
                     f"{r['signs_exact_winding']} | {r['sign_disagreements']} | {r['boundary_edges']} | "
                     f"{r['bricks_sign_fallback']} |")
    lines += ["", f"Largest error {worst:.2e} of the diagonal (target ≤ 1e-6); {wrong} sign disagreements "
              "(target 0)."]
    (RESULTS / "exact.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
