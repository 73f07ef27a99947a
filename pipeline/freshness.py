"""Provenance of stage outputs: what each came from, and which outputs are still current.

Every stage that finishes writes ``<mesh dir>/provenance/<stage>.json``::

    {"stage": "tile", "key": "<random hex, new each run>",
     "config": {...the stage's config section...},
     "upstream": {"stage": "sdf", "key": "<the sdf record's key when tile read its output>"}}

The repair stage's upstream is the source file itself (``path``, ``size``, ``mtime_ns``). A
stage's outputs are *current* when its record exists, its marker file (``STAGE_MARKERS``)
exists, its config equals the batch's config section, and its upstream is current and is the
very run it read (same key). Because a key is new on every run, a stage that reran makes
everything after it stale even if its config did not change.

:func:`prune_stale` removes the outputs of the first stale stage and of every stage after it,
so a folder never holds results of different configs or inputs side by side (the summary and
report read whatever is left).
"""

from __future__ import annotations

import json
import logging
import shutil
import uuid
from pathlib import Path
from typing import Any

from sdfbake.pipeline.atomic import write_json

log = logging.getLogger("sdfbake.freshness")

ORDER = ["repair", "sdf", "tile", "turntable", "validate"]

# stage → the config section it reads
SECTIONS = {"repair": "repair", "sdf": "sdf", "tile": "tile", "turntable": "render",
            "validate": "validate"}

# stage → what it writes inside the mesh folder (files or folders), removed when stale
OUTPUTS = {
    "repair": ("repaired.ply", "repair.json"),
    "sdf": ("sdf_exact.npz", "sdf.json"),
    "tile": ("sdf.safetensors", "sdf.vdb", "bake.json"),
    "turntable": ("turntable",),
    "validate": ("validation.json", "validation"),
}

RECORD_DIR = "provenance"


def record_path(mesh_dir: Path, stage: str) -> Path:
    return mesh_dir / RECORD_DIR / f"{stage}.json"


def read_record(mesh_dir: Path, stage: str) -> dict[str, Any] | None:
    """A stage's provenance record, or None when missing or unreadable."""
    try:
        return json.loads(record_path(mesh_dir, stage).read_text())
    except (OSError, ValueError):
        return None


def source_identity(source: str | Path) -> dict[str, Any] | None:
    """What the repair stage records of its input file: path, size, mtime; None if missing."""
    try:
        st = Path(source).stat()
    except OSError:
        return None
    return {"path": str(source), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def upstream_identity(mesh_dir: Path, stage: str, source: str | Path) -> dict[str, Any] | None:
    """What ``stage`` reads as its input right now: the source file for repair, else the
    previous stage's record key."""
    i = ORDER.index(stage)
    if i == 0:
        return source_identity(source)
    rec = read_record(mesh_dir, ORDER[i - 1])
    return {"stage": ORDER[i - 1], "key": rec["key"]} if rec else None


def begin(mesh_dir: Path, stage: str, source: str | Path) -> dict[str, Any] | None:
    """Called as a stage starts: forget its old record; return the upstream it is reading."""
    record_path(mesh_dir, stage).unlink(missing_ok=True)
    return upstream_identity(mesh_dir, stage, source)


def finish(mesh_dir: Path, stage: str, section: dict[str, Any],
           upstream: dict[str, Any] | None) -> None:
    """Called once a stage's outputs are in place: write its record with a fresh key."""
    write_json(record_path(mesh_dir, stage), {
        "stage": stage, "key": uuid.uuid4().hex, "config": section, "upstream": upstream,
    })


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


def is_current(mesh_dir: Path, stage: str, section: dict[str, Any], source: str | Path) -> bool:
    """Whether ``stage``'s outputs came from ``section`` and from the current upstream.

    Only the stage itself is checked; :func:`current_stages` checks the chain.
    """
    from sdfbake.pipeline.workflow import STAGE_MARKERS

    rec = read_record(mesh_dir, stage)
    if rec is None or not (mesh_dir / STAGE_MARKERS[stage]).exists():
        return False
    if _canonical(rec.get("config")) != _canonical(section):
        return False
    up = upstream_identity(mesh_dir, stage, source)
    return up is not None and _canonical(rec.get("upstream")) == _canonical(up)


def stage_section(config: dict[str, Any], section: str) -> dict[str, Any]:
    """What a stage reads of ``config``: its section, and for repair ``open_surfaces`` from the
    sdf section too (repair keeps an open surface for a shell bake, or refuses it). What the
    stage ran with is what its record holds, so freshness compares the same thing."""
    out = dict(config.get(section) or {})
    if section == "repair":
        out["open_surfaces"] = (config.get("sdf") or {}).get("open_surfaces", "refuse")
    return out


def current_stages(mesh_dir: Path, config: dict[str, Any], source: str | Path) -> list[str]:
    """The leading stages (in ``ORDER``) whose outputs are current for ``config``."""
    out: list[str] = []
    for stage in ORDER:
        if not is_current(mesh_dir, stage, stage_section(config, SECTIONS[stage]), source):
            break
        out.append(stage)
    return out


def prune_stale(mesh_dir: Path, config: dict[str, Any], source: str | Path,
                stop_after: str = "validate") -> list[str]:
    """Remove the outputs of every stage from the first stale one on; return the current ones.

    An ``error.json`` of a stage after ``stop_after`` is removed too: that stage is not part of
    this batch, so its old failure says nothing about the current results.
    """
    if not mesh_dir.is_dir():
        return []
    current = current_stages(mesh_dir, config, source)
    for stage in ORDER[len(current):]:
        found = [mesh_dir / name for name in OUTPUTS[stage] if (mesh_dir / name).exists()]
        record = record_path(mesh_dir, stage)
        if record.exists():
            found.append(record)
        for p in found:
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink(missing_ok=True)
        if found:
            log.info("%s: removed the stale outputs of %s", mesh_dir.name, stage)
    err = mesh_dir / "error.json"
    try:
        failed_stage = json.loads(err.read_text()).get("stage")
    except (OSError, ValueError):
        failed_stage = None
    if failed_stage in ORDER and ORDER.index(failed_stage) > ORDER.index(stop_after):
        err.unlink(missing_ok=True)
    return current
