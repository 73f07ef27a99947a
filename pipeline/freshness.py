"""Provenance of stage outputs: what each came from, and which outputs are still current.

Every stage that finishes writes ``<mesh dir>/provenance/<stage>.json``::

    {"stage": "tile", "key": "<random hex, new each run>",
     "config": {...the stage's config section...},
     "upstream": {"stage": "sdf", "key": "<the sdf record's key when tile read its output>"}}

The repair stage's upstream is the source file itself (``path``, ``size``, ``mtime_ns``); every
other stage's is the stage in ``UPSTREAM``: a chain, except that ``samples`` and ``turntable``
both read ``tile``, so samples never hold up or invalidate a turntable. A stage's outputs are
*current* when its record exists, its marker file (``STAGE_MARKERS``) exists, its config equals
the batch's config section, and its upstream is current and is the very run it read (same
key). Because a key is new on every run, a stage that reran makes everything downstream of it
stale even if its config did not change.

:func:`prune_stale` removes the outputs of every stage that is not current, so a folder never
holds results of different configs or inputs side by side (the summary and report read
whatever is left). ``samples`` with ``samples.enabled: false`` is never current: its outputs
of an earlier batch are removed.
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

ORDER = ["repair", "sdf", "tile", "samples", "turntable", "validate"]

# stage → the stage whose outputs it reads (repair reads the source file)
UPSTREAM = {"sdf": "repair", "tile": "sdf", "samples": "tile", "turntable": "tile",
            "validate": "turntable"}

# stages that run only when their section says ``enabled: true``
OPTIONAL = ("samples",)

# stage → the config section it reads
SECTIONS = {"repair": "repair", "sdf": "sdf", "tile": "tile", "samples": "samples",
            "turntable": "render", "validate": "validate"}

# stage → what it writes inside the mesh folder (files or folders), removed when stale
OUTPUTS = {
    "repair": ("repaired.ply", "repair.json"),
    "sdf": ("sdf_exact.npz", "sdf.json"),
    "tile": ("sdf.safetensors", "sdf.vdb", "bake.json"),
    "samples": ("samples.npz", "samples.json"),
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


def enabled(stage: str, config: dict[str, Any]) -> bool:
    """Whether a batch with ``config`` runs ``stage`` at all (optional stages: ``OPTIONAL``)."""
    return stage not in OPTIONAL or bool(config.get(SECTIONS[stage], {}).get("enabled", False))


def batch_stages(config: dict[str, Any], stop_after: str | None = None) -> list[str]:
    """The stages a batch runs for each mesh, in ``ORDER``: up to ``stop_after`` (default the
    config's), the disabled optional ones left out."""
    stop_after = stop_after or config.get("stop_after", "validate")
    return [s for s in ORDER[: ORDER.index(stop_after) + 1] if enabled(s, config)]


def upstream_identity(mesh_dir: Path, stage: str, source: str | Path) -> dict[str, Any] | None:
    """What ``stage`` reads as its input right now: the source file for repair, else its
    ``UPSTREAM`` stage's record key."""
    if stage not in UPSTREAM:
        return source_identity(source)
    rec = read_record(mesh_dir, UPSTREAM[stage])
    return {"stage": UPSTREAM[stage], "key": rec["key"]} if rec else None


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
    """The stages (in ``ORDER``) whose outputs, and whose upstream's, are current for ``config``."""
    out: list[str] = []
    for stage in ORDER:
        if stage in UPSTREAM and UPSTREAM[stage] not in out:
            continue
        if enabled(stage, config) and is_current(mesh_dir, stage, stage_section(config, SECTIONS[stage]),
                                                 source):
            out.append(stage)
    return out


def prune_stale(mesh_dir: Path, config: dict[str, Any], source: str | Path,
                stop_after: str = "validate") -> list[str]:
    """Remove the outputs of every stage that is not current; return the current ones.

    An ``error.json`` of a stage after ``stop_after`` is removed too: that stage is not part of
    this batch, so its old failure says nothing about the current results.
    """
    if not mesh_dir.is_dir():
        return []
    current = current_stages(mesh_dir, config, source)
    for stage in [s for s in ORDER if s not in current]:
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
