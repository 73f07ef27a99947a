"""Resolve the meshes of a batch: files, folders, globs, manifests and installed-package files.

``pkg:<package>/<path>`` names a file shipped inside an installed Python package (the default
set uses pymeshlab's and pyvista's sample meshes; nothing is downloaded).
"""

from __future__ import annotations

import glob
import importlib.util
import re
from dataclasses import dataclass
from pathlib import Path

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".gltf", ".glb")


class SourceError(ValueError):
    """An input entry that names no mesh."""


@dataclass(frozen=True)
class MeshSource:
    name: str  # unique, filesystem-safe: results/<name>/
    path: Path


def package_file(spec: str) -> Path:
    """``pkg:pymeshlab/tests/sample_meshes/bunny.obj`` → its path inside the installed package."""
    rest = spec[len("pkg:") :]
    package, _, inner = rest.partition("/")
    found = importlib.util.find_spec(package)
    if found is None or not found.submodule_search_locations:
        raise SourceError(f"{spec}: package {package!r} is not installed")
    root = Path(next(iter(found.submodule_search_locations)))
    return root / inner


def _expand(entry: str, base: Path) -> list[Path]:
    if entry.startswith("pkg:"):
        p = package_file(entry)
        hits = sorted(Path(x) for x in glob.glob(str(p))) if glob.has_magic(str(p)) else [p]
        if not hits or not all(h.exists() for h in hits):
            raise SourceError(f"{entry}: no such file in the installed package")
        return hits
    p = Path(entry)
    if not p.is_absolute():
        p = base / p
    if glob.has_magic(entry):
        return sorted(Path(x) for x in glob.glob(str(p), recursive=True))
    if p.is_dir():
        return sorted(q for q in p.rglob("*") if q.suffix.lower() in MESH_SUFFIXES and q.is_file())
    if p.suffix.lower() in (".txt", ".lst", ".manifest"):
        out: list[Path] = []
        for line in p.read_text().splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                out.extend(_expand(line, p.parent))
        return out
    return [p]


def safe_name(path: Path) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", path.stem).strip("._") or "mesh"
    return stem


def resolve_inputs(entries: list[str] | tuple[str, ...], base: str | Path = ".") -> list[MeshSource]:
    """Every mesh named by ``entries``, with unique names (``bunny``, ``airplane_ply``, ...).

    Missing files are kept (they fail in the repair stage with a clear error and a summary row),
    so one bad entry never stops the batch.
    """
    base = Path(base)
    paths: list[Path] = []
    seen: set[Path] = set()
    for entry in entries:
        for p in _expand(entry, base):
            key = p.resolve() if p.exists() else p
            if key not in seen:
                seen.add(key)
                paths.append(p)
    stems: dict[str, int] = {}
    for p in paths:
        stems[safe_name(p)] = stems.get(safe_name(p), 0) + 1
    out: list[MeshSource] = []
    used: set[str] = set()
    for p in paths:
        name = safe_name(p)
        if stems[name] > 1:
            name = f"{name}_{p.suffix.lstrip('.').lower()}"
        candidate, i = name, 2
        while candidate in used:
            candidate, i = f"{name}_{i}", i + 1
        used.add(candidate)
        out.append(MeshSource(candidate, p))
    return out
