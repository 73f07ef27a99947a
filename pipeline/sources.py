"""Resolve the meshes of a batch: files, folders, globs, manifests and installed-package files.

``pkg:<package>/<path>`` names a file shipped inside an installed Python package (the default
set uses pymeshlab's and pyvista's sample meshes; nothing is downloaded).
"""

from __future__ import annotations

import glob
import importlib.util
import re
import unicodedata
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


# top-level entries of an output folder that a mesh's folder must not take
RESERVED_NAMES = frozenset({"logs", "shards", "summary.csv", "report.html"})


def safe_name(path: Path) -> str:
    """A folder name from a file's stem: Unicode letters and digits kept (NFC), ``.`` and ``-``
    kept, every other run of characters one ``_`` (``méš.obj`` → ``méš``, ``a b.ply`` → ``a_b``)."""
    stem = unicodedata.normalize("NFC", path.stem)
    name = re.sub(r"[^\w.-]+", "_", stem).strip("._") or "mesh"
    return f"mesh_{name}" if name in RESERVED_NAMES else name


def _qualified(path: Path, depth: int, with_suffix: bool) -> str:
    """The stem led by its ``depth`` nearest parent folders (and trailed by its suffix)."""
    parents = [safe_name(Path(part)) for part in path.absolute().parent.parts[1:]]
    parts = [*(parents[-depth:] if depth else []), safe_name(path)]
    if with_suffix and path.suffix:
        parts.append(safe_name(Path(path.suffix.lstrip("."))))
    return "_".join(parts)


def unique_names(paths: list[Path]) -> dict[Path, str]:
    """Each path's output folder name: its :func:`safe_name`, unless another path of the set has
    the same one; then each of those takes as few parent folders as tell them apart
    (``a/cube.obj``, ``b/cube.obj`` → ``a_cube``, ``b_cube``), and its suffix when only that
    differs (``cube.obj``, ``cube.ply`` → ``cube_obj``, ``cube_ply``).

    The result depends on the set of paths only, never on their order. Names are compared
    case-insensitively (two results must not meet on a case-insensitive filesystem).
    """
    groups: dict[str, list[Path]] = {}
    for p in paths:
        groups.setdefault(safe_name(p).casefold(), []).append(p)
    names: dict[Path, str] = {}
    for group in groups.values():
        if len(group) == 1:
            names[group[0]] = safe_name(group[0])
            continue
        depth = max(len(p.absolute().parts) for p in group)
        for with_suffix, k in [(False, k) for k in range(1, depth)] + [(True, k) for k in range(depth)]:
            candidate = {p: _qualified(p, k, with_suffix) for p in group}
            if len({c.casefold() for c in candidate.values()}) == len(group):
                names.update(candidate)
                break
        else:  # indistinguishable even by their full paths: numbered in path order
            for i, p in enumerate(sorted(group, key=str)):
                names[p] = f"{safe_name(p)}_{i + 1}"
    # a qualified name may meet another path's plain one (a/cube.obj beside a_cube.obj)
    taken: set[str] = set()
    for p in sorted(names, key=lambda q: (names[q] != safe_name(q), str(q))):
        name, i = names[p], 2
        while name.casefold() in taken:
            name, i = f"{names[p]}_{i}", i + 1
        names[p] = name
        taken.add(name.casefold())
    return names


def expand_entry(entry: str, base: str | Path = ".") -> list[Path]:
    """The mesh files one input entry names (a missing plain file is kept, see below)."""
    return _expand(entry, Path(base))


def resolve_inputs(entries: list[str] | tuple[str, ...], base: str | Path = ".") -> list[MeshSource]:
    """Every mesh named by ``entries`` (in their order), each with its folder name
    (:func:`unique_names`).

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
    names = unique_names(paths)
    return [MeshSource(names[p], p) for p in paths]
