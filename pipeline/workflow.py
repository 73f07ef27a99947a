"""The batch around the stages: the Snakemake command, resource estimates, and summary.csv."""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

from sdfbake.pipeline.atomic import write_bytes

log = logging.getLogger("sdfbake.workflow")

# the stages in order, each with the file whose presence says a mesh went through it
# (samples: only with samples.enabled, see freshness.batch_stages)
STAGE_MARKERS = {"repair": "repair.json", "sdf": "sdf.json", "tile": "bake.json",
                 "samples": "samples.json", "turntable": "turntable/render.json",
                 "validate": "validation.json"}

SUMMARY_COLUMNS = [
    "name", "status", "failed_stage", "reason", "source",
    "repair_path", "watertight_before", "faces_before", "faces_after",
    "resolution", "bricks", "grid_bytes", "bytes_per_brick_voxel", "bytes_per_dense_voxel",
    "quant_max_error_voxels", "quant_rms_error_voxels",
    "repair_s", "sdf_s", "tile_s", "render_s", "validate_s",
    "iou_min", "depth_p99_voxels", "field_max_error_voxels", "original_hausdorff_voxels", "validation",
]


def snakefile_path() -> Path:
    """The workflow's Snakefile: installed beside the stages, or the source checkout's."""
    import sdfbake.pipeline

    here = Path(sdfbake.pipeline.__file__).resolve().parent
    for candidate in (here / "Snakefile", here.parent / "Snakefile"):
        if candidate.exists():
            return candidate
    raise FileNotFoundError(f"no Snakefile found beside {here}")


def snakemake_command(configfile: Path, workdir: Path, cores: int, extra: list[str] = ()) -> list[str]:
    return [
        sys.executable, "-m", "snakemake",
        "--snakefile", str(snakefile_path()),
        "--configfile", str(configfile),
        "--directory", str(workdir),
        "--cores", str(cores),
        "--keep-going",          # one bad mesh never stops the batch
        "--rerun-incomplete",    # after a crash, redo what was unfinished
        # not "code": a different -j (hence {threads}) or an edit of ours must not rebake a batch
        "--rerun-triggers", "mtime", "params", "input",
        "--printshellcmds",
        *extra,
    ]


LOCAL_EXECUTORS = ("local", "dryrun", "touch")
# set to "1" in the engine's environment by `sdfbake bake`, which writes the batch summary and
# the report after the engine stops: the Snakefile's own onsuccess/onerror hook then skips it
SUMMARY_BY_CALLER = "SDFBAKE_SUMMARY_BY_CALLER"


def job_layout(jobs: str, snakemake_args: list[str]) -> str:
    """``batch.jobs`` resolved: ``auto`` is ``stage`` when ``snakemake_args`` name an executor
    that runs jobs elsewhere (:func:`runs_locally`), else ``chain``."""
    if jobs != "auto":
        return jobs
    return "chain" if runs_locally(snakemake_args) else "stage"


def runs_locally(snakemake_args: list[str]) -> bool:
    """Whether Snakemake run with ``snakemake_args`` runs its jobs on this machine: no
    ``--executor``/``-e`` other than local, and no ``--profile``/``--workflow-profile`` folder
    whose config.yaml names one (a profile Snakemake finds elsewhere is taken for local)."""
    import yaml

    executor = "local"
    args = [part for a in snakemake_args for part in (a.split("=", 1) if a.startswith("--") else [a])]
    for flag, value in zip(args, args[1:]):
        if flag in ("--executor", "-e"):
            executor = value
        elif flag in ("--profile", "--workflow-profile"):
            try:
                executor = (yaml.safe_load((Path(value) / "config.yaml").read_text()) or {}).get(
                    "executor", executor)
            except (OSError, yaml.YAMLError, AttributeError):
                pass  # a named profile Snakemake finds elsewhere: its executor is unknown here
    return executor in LOCAL_EXECUTORS


# What a scheduler reserves before the mesh is known: the sdf stage's own estimate for a mesh
# of this size and area in the unit cube (pymeshlab's bunny: 56k faces, area 1.9).
TYPICAL_FACES = 200_000
TYPICAL_AREA = 2.0


def sdf_mem_mb(resolution: int, band_voxels: float = 3.0, workers: int = 2, engine: str = "native") -> int:
    """Declared memory of an sdf/tile job (what a cluster scheduler reserves), MB."""
    from sdfbake.pipeline.sdf import estimate_memory_mb

    return int(estimate_memory_mb(TYPICAL_FACES, resolution, TYPICAL_AREA, band_voxels, workers, engine))


def read_json(path: Path) -> dict[str, Any] | None:
    """A stage's JSON output, or None when it is missing or unreadable."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def summary_row(name: str, source: str | Path, mesh_dir: Path,
                stop_after: str = "validate", interrupted: bool = False) -> dict[str, Any]:
    """One mesh's summary.csv row from the JSON files in ``mesh_dir``.

    ``status`` is ``ok`` / ``invalid`` (validated: passed / not), ``stopped after <stage>``
    (went through every stage up to ``stop_after`` < validate), ``failed`` (``failed_stage`` and
    ``reason`` say where and why), ``interrupted`` (the bake was stopped before this mesh
    finished) or ``incomplete`` (not finished for another reason).
    """
    row: dict[str, Any] = {c: "" for c in SUMMARY_COLUMNS}
    row.update(name=name, source=str(source))
    err = read_json(mesh_dir / "error.json")
    repair = read_json(mesh_dir / "repair.json") or {}
    bake = read_json(mesh_dir / "bake.json") or {}
    render = read_json(mesh_dir / "turntable" / "render.json") or {}
    validation = read_json(mesh_dir / "validation.json") or {}
    rep = repair.get("report", {})
    before, after = rep.get("before", {}), rep.get("after", {})
    row.update(
        repair_path=rep.get("path", ""),
        watertight_before=before.get("watertight", ""),
        faces_before=before.get("faces", ""),
        faces_after=after.get("faces", ""),
        repair_s=_fmt(rep.get("timings", {}).get("total_s")),
    )
    if bake:
        sizes, secs, errs = bake.get("sizes", {}), bake.get("seconds", {}), bake.get("errors", {})
        row.update(
            resolution=bake.get("resolution", ""),
            bricks=bake.get("counts", {}).get("bricks", ""),
            grid_bytes=sizes.get("grid_bytes", ""),
            bytes_per_brick_voxel=_fmt(sizes.get("bytes_per_brick_voxel")),
            bytes_per_dense_voxel=_fmt(sizes.get("bytes_per_dense_voxel")),
            quant_max_error_voxels=_fmt(errs.get("quant_max_error_voxels")),
            quant_rms_error_voxels=_fmt(errs.get("quant_rms_error_voxels")),
            sdf_s=_fmt(secs.get("sdf")),
            tile_s=_fmt(secs.get("tile")),
        )
    if render:
        row["render_s"] = _fmt(render.get("total_seconds", render.get("seconds")))
    if validation:
        row.update(
            iou_min=_fmt(validation.get("iou_min")),
            depth_p99_voxels=_fmt(validation.get("depth_p99_voxels")),
            field_max_error_voxels=_fmt(validation.get("field_max_error_voxels")),
            original_hausdorff_voxels=_fmt(validation.get("original_hausdorff_voxels")),
            validation="pass" if validation.get("passed") else "fail",
            validate_s=_fmt(validation.get("seconds")),
        )
    finished = (mesh_dir / STAGE_MARKERS[stop_after]).exists()
    if err:
        row.update(status="failed", failed_stage=err.get("stage", ""), reason=err.get("message", ""))
    elif finished and stop_after != "validate":
        row["status"] = f"stopped after {stop_after}"
    elif finished:
        row["status"] = "ok" if validation.get("passed") else "invalid"
        if not validation.get("passed"):
            row["reason"] = "; ".join(validation.get("reasons", []))
    elif interrupted:
        row.update(status="interrupted",
                   reason="the bake was interrupted first; the same command resumes it")
    else:
        row.update(status="incomplete", reason="not finished (see the stage logs)")
    return row


def write_summary(out_dir: str | Path, sources: dict[str, Path], stop_after: str = "validate",
                  interrupted: bool = False) -> Path:
    """``<out_dir>/summary.csv``: one row a mesh (``name`` ↔ ``source``), the failed ones with
    their reason (see :func:`summary_row`)."""
    out_dir = Path(out_dir)
    rows = [summary_row(name, src, out_dir / name, stop_after, interrupted)
            for name, src in sorted(sources.items())]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS)
    w.writeheader()
    w.writerows(rows)
    path = out_dir / "summary.csv"
    write_bytes(path, buf.getvalue().encode())
    failed = [r for r in rows if r["status"] != "ok"]
    log.info("summary: %d meshes, %d not ok → %s", len(rows), len(failed), path)
    return path


def finish_batch(out_dir: str | Path, sources: dict[str, Path], config: dict[str, Any],
                 interrupted: bool = False) -> Path:
    """Remove stale stage outputs (:func:`sdfbake.pipeline.freshness.prune_stale`), then write
    ``summary.csv``, ``dataset.csv`` (:mod:`sdfbake.pipeline.dataset`) and ``report.html`` from
    what is left; returns the summary's path.

    ``config`` is the batch's config with its defaults filled in (what the stages received).
    """
    from sdfbake.pipeline.freshness import prune_stale

    out_dir = Path(out_dir)
    stop_after = config.get("stop_after", "validate")
    for name, src in sources.items():
        prune_stale(out_dir / name, config, src, stop_after)
    path = write_summary(out_dir, sources, stop_after, interrupted)
    from sdfbake.pipeline.dataset import write_dataset

    write_dataset(out_dir, sources, config)
    try:
        from sdfbake.pipeline.report import write_report

        write_report(out_dir, sources, stop_after)
    except Exception as exc:  # the report must never hide the summary
        log.warning("report not written: %s", exc)
    return path


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "" if v is None else v


def cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
