"""The dataset index ``OUT/dataset.csv``: one row a mesh, with a split that never moves.

Written with the batch summary (:func:`sdfbake.pipeline.workflow.finish_batch`) from the JSON
files of each mesh folder; read by :mod:`sdfbake.pipeline.data`. Paths are relative to the
folder that holds ``dataset.csv``, so a results folder can be moved or copied whole.

A mesh's ``split`` (train / val / test) is a function of its source path alone:
``u = SHA-256(path)`` read as a fraction in [0, 1), train when ``u < split_train``, val when
``u < split_train + split_val``, else test. Adding or removing meshes never moves another
mesh, and the fractions hold in expectation (a binomial count, not an exact one).
"""

from __future__ import annotations

import csv
import hashlib
import io
import logging
from pathlib import Path
from typing import Any

import numpy as np

from sdfbake.pipeline.atomic import write_bytes
from sdfbake.pipeline.workflow import read_json, summary_row

log = logging.getLogger("sdfbake.dataset")

DATASET_FILE = "dataset.csv"

DATASET_COLUMNS = [
    "name", "split", "status", "validation", "source",
    "grid", "vdb", "samples", "resolution", "voxel_size",
    "bounds_min", "bounds_max",  # world bounding box of the repaired mesh, "x y z"
    "near", "uniform", "normalization", "scale",  # scale: normalized units per world unit
]

SPLITS = ("train", "val", "test")


def split_fraction(source: str | Path) -> float:
    """The source path's place in [0, 1): its SHA-256 (UTF-8 path text), first 8 bytes."""
    digest = hashlib.sha256(str(source).encode("utf-8", "surrogateescape")).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def split_of(source: str | Path, split_train: float, split_val: float) -> str:
    """``train``, ``val`` or ``test`` for a source path (see the module's docstring)."""
    u = split_fraction(source)
    if u < split_train:
        return "train"
    return "val" if u < split_train + split_val else "test"


def _vec(v: Any) -> str:
    return " ".join(f"{x:.9g}" for x in v)


def dataset_row(name: str, source: str | Path, mesh_dir: Path, root: Path,
                split_train: float, split_val: float, stop_after: str = "validate"
                ) -> dict[str, Any]:
    """One mesh's row of ``dataset.csv`` (empty cells for what the mesh has not got)."""
    row: dict[str, Any] = {c: "" for c in DATASET_COLUMNS}
    summary = summary_row(name, source, mesh_dir, stop_after)
    row.update(name=name, source=str(source), status=summary["status"],
               validation=summary["validation"], split=split_of(source, split_train, split_val))
    for column, file in (("grid", "sdf.safetensors"), ("vdb", "sdf.vdb"),
                         ("samples", "samples.npz")):
        if (mesh_dir / file).exists():
            row[column] = (mesh_dir / file).relative_to(root).as_posix()
    bake = read_json(mesh_dir / "bake.json") or {}
    row.update(resolution=bake.get("resolution", ""), voxel_size=bake.get("voxel_size", ""))
    repair = read_json(mesh_dir / "repair.json") or {}
    bbox = repair.get("report", {}).get("after", {}).get("bbox")
    if bbox and repair.get("world_from_canonical"):
        m = np.asarray(repair["world_from_canonical"], np.float64)
        ends = np.asarray(bbox, np.float64) @ m[:3, :3].T + m[:3, 3]
        row.update(bounds_min=_vec(ends.min(axis=0)), bounds_max=_vec(ends.max(axis=0)))
    samples = read_json(mesh_dir / "samples.json") if row["samples"] else None
    if samples:
        row.update(near=samples.get("near", ""), uniform=samples.get("uniform", ""),
                   normalization=samples.get("normalization", ""),
                   scale=f"{samples['scale']:.9g}" if "scale" in samples else "")
    return row


def write_dataset(out_dir: str | Path, sources: dict[str, Path], config: dict[str, Any]) -> Path:
    """``<out_dir>/dataset.csv``: one row a mesh of ``sources`` (name → source path), sorted by
    name; ``config`` is the batch's config with its defaults filled in."""
    out_dir = Path(out_dir)
    split = config.get("dataset", {})
    train, val = split.get("split_train", 0.8), split.get("split_val", 0.1)
    stop_after = config.get("stop_after", "validate")
    rows = [dataset_row(name, src, out_dir / name, out_dir, train, val, stop_after)
            for name, src in sorted(sources.items())]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=DATASET_COLUMNS)
    w.writeheader()
    w.writerows(rows)
    path = out_dir / DATASET_FILE
    write_bytes(path, buf.getvalue().encode())
    counts = {s: sum(r["split"] == s for r in rows) for s in SPLITS}
    log.info("dataset: %d meshes (%s) → %s", len(rows),
             ", ".join(f"{v} {k}" for k, v in counts.items()), path)
    return path
