"""File adapters of the stages, run one per Snakemake job: ``python -m sdfbake.pipeline.stages``.

Each adapter only moves files and arguments: read inputs, call the pure core, write outputs
atomically. A stage that fails writes ``<mesh dir>/error.json`` (stage, problem, message) and
exits 1, so Snakemake (``--keep-going``) marks that mesh failed and goes on with the others;
the batch summary reads the file. Nothing partial is ever left behind.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np

from sdfbake.pipeline.atomic import atomic_path, write_json
from sdfbake.pipeline.errors import BakeError

log = logging.getLogger("sdfbake.stages")

ERROR_FILE = "error.json"


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def run_guarded(stage: str, mesh_dir: Path, source: str, body: Callable[[], None]) -> int:
    """Run ``body``; on failure record ``error.json`` in ``mesh_dir`` and return 1."""
    mesh_dir.mkdir(parents=True, exist_ok=True)
    stale = mesh_dir / ERROR_FILE
    if stale.exists():
        stale.unlink()
    t0 = time.perf_counter()
    try:
        body()
    except BakeError as exc:
        log.error("%s", exc)
        write_json(stale, {"stage": stage, "source": source, "problem": exc.problem,
                           "message": str(exc), "hint": exc.hint})
        return 1
    except MemoryError:
        msg = f"{source}: {stage}: out of memory"
        log.error("%s", msg)
        write_json(stale, {"stage": stage, "source": source, "problem": "out of memory",
                           "message": msg, "hint": "lower sdf.resolution"})
        return 1
    except Exception as exc:  # an internal error: keep the traceback in the log, not the summary
        log.error("internal error in stage %s:\n%s", stage, traceback.format_exc())
        msg = f"{source}: {stage}: internal error: {type(exc).__name__}: {exc}"
        write_json(stale, {"stage": stage, "source": source, "problem": "internal error",
                           "message": msg, "hint": "see the stage log"})
        return 1
    log.info("%s done in %.2f s", stage, time.perf_counter() - t0)
    return 0


# ---- sparse exact SDF on disk (the hand-over between the sdf and tile stages) -----------------

def save_sparse(path: Path, sparse: Any) -> None:
    arrays: dict[str, np.ndarray] = {}
    scalars: dict[str, Any] = {}
    for f in dataclasses.fields(sparse):
        v = getattr(sparse, f.name)
        if isinstance(v, np.ndarray):
            arrays[f.name] = v
        else:
            scalars[f.name] = v
    arrays["__scalars__"] = np.frombuffer(json.dumps(scalars, default=float).encode(), dtype=np.uint8)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def load_sparse(path: Path) -> Any:
    from sdfbake.pipeline.sdf import SparseSdf

    with np.load(path, allow_pickle=False) as z:
        scalars = json.loads(bytes(z["__scalars__"]).decode())
        arrays = {k: z[k] for k in z.files if k != "__scalars__"}
    return SparseSdf(**arrays, **scalars)


# ---- stages --------------------------------------------------------------------------------------

def stage_repair(args: argparse.Namespace) -> None:
    from sdfbake.pipeline.config import RepairConfig
    from sdfbake.pipeline.repair import repair_file

    cfg = RepairConfig(**json.loads(args.cfg))
    repair_file(args.src, args.out_dir / "repaired.ply", args.out_dir / "repair.json", cfg)


def stage_sdf(args: argparse.Namespace) -> None:
    from sdfbake.pipeline.config import SdfConfig
    from sdfbake.pipeline.meshio import load_mesh
    from sdfbake.pipeline.sdf import compute_sdf

    cfg = dataclasses.replace(SdfConfig(**json.loads(args.cfg)), workers=args.threads)
    t0 = time.perf_counter()
    V, F = load_mesh(args.out_dir / "repaired.ply")
    sparse = compute_sdf(V, F, cfg, path=args.src, progress=_progress("sdf"))
    seconds = time.perf_counter() - t0
    save_sparse(args.out_dir / "sdf_exact.npz", sparse)
    write_json(args.out_dir / "sdf.json", {"seconds": seconds, "config": dataclasses.asdict(cfg),
                                          **_jsonable(sparse.report)})


def stage_tile(args: argparse.Namespace) -> None:
    from sdfbake.pipeline.config import TileConfig
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.pipeline.tile import tile_file

    cfg = TileConfig(**json.loads(args.cfg))
    d = args.out_dir
    repair = json.loads((d / "repair.json").read_text())
    sdf_report = json.loads((d / "sdf.json").read_text())
    world_from_canonical = np.asarray(repair["world_from_canonical"], dtype=np.float64)
    sparse = load_sparse(d / "sdf_exact.npz")
    t0 = time.perf_counter()
    tile_report = tile_file(sparse, d / "sdf.safetensors", world_from_canonical, cfg.bits, args.src)
    t_tile = time.perf_counter() - t0
    grid = load_grid(d / "sdf.safetensors")
    t_vdb = None
    if cfg.vdb:
        from sdfbake.renderer.vdb import write_vdb

        t0 = time.perf_counter()
        write_vdb(d / "sdf.vdb", grid)
        t_vdb = time.perf_counter() - t0
    n = grid.resolution
    n_bricks = int(grid.tensors["brick_data"].shape[0])
    grid_bytes = (d / "sdf.safetensors").stat().st_size
    bake = {
        "name": d.name,
        "source": args.src,
        "source_sha256": repair.get("source_sha256"),
        "repair_path": repair.get("report", {}).get("path"),
        "resolution": n,
        "voxel_size": grid.voxel_size,
        "bits": cfg.bits,
        "seconds": {"repair": repair.get("report", {}).get("timings", {}).get("total_s"),
                    "sdf": sdf_report.get("seconds"), "tile": t_tile, "vdb": t_vdb},
        "counts": {"bricks": n_bricks, "nodes": int(grid.tensors["node_child"].shape[0]),
                   "queries": sdf_report.get("queries")},
        "sizes": {"grid_bytes": grid_bytes,
                  "vdb_bytes": (d / "sdf.vdb").stat().st_size if cfg.vdb else None,
                  "bytes_per_dense_voxel": grid_bytes / float(n) ** 3,
                  "bytes_per_brick_voxel": grid_bytes / max(1, n_bricks * 512)},
        "errors": _jsonable(tile_report),
        "grid_sha256": sha256_file(d / "sdf.safetensors"),
    }
    write_json(d / "bake.json", bake)


STAGES: dict[str, Callable[[argparse.Namespace], None]] = {
    "repair": stage_repair,
    "sdf": stage_sdf,
    "tile": stage_tile,
}


def _progress(stage: str) -> Callable[[int, int, str], None]:
    last = [0.0]

    def report(done: int, total: int, phase: str = "") -> None:
        now = time.perf_counter()
        if now - last[0] > 2.0 or done == total:
            last[0] = now
            log.info("%s %s: %d/%d (%.0f%%)", stage, phase, done, total, 100.0 * done / max(1, total))

    return report


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sdfbake.pipeline.stages", description=__doc__)
    p.add_argument("stage", choices=sorted(STAGES))
    p.add_argument("--src", required=True, help="the original mesh file")
    p.add_argument("--out-dir", type=Path, required=True, help="results/<name>")
    p.add_argument("--cfg", default="{}", help="the stage's config section, JSON")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return run_guarded(args.stage, args.out_dir, args.src, lambda: STAGES[args.stage](args))


if __name__ == "__main__":
    sys.exit(main())
