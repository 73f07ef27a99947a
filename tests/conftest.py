"""Shared fixtures. tests/ is put on sys.path so tests can ``from meshes import ...``."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

import meshes  # noqa: E402


def _package_root(name: str) -> Path:
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        pytest.skip(f"{name} is not installed")
    return Path(next(iter(spec.submodule_search_locations)))


@pytest.fixture(scope="session")
def bunny_soup_path() -> Path:
    """pymeshlab's sample bunny: 10k triangles, unwelded (a triangle soup)."""
    return _package_root("pymeshlab") / "tests" / "sample_meshes" / "bunny10k_textured.obj"


@pytest.fixture(scope="session")
def airplane_path() -> Path:
    """pyvista's sample airplane: an open surface (224 boundary edges)."""
    return _package_root("pyvista") / "examples" / "airplane.ply"


@pytest.fixture
def icosphere_mesh():
    return meshes.icosphere(2)


@pytest.fixture
def box():
    return meshes.box_mesh()
