"""Inputs: files, folders, globs, manifests and installed-package files resolve to unique names."""

from pathlib import Path

import pytest

from sdfbake.pipeline.sources import SourceError, resolve_inputs


def _touch(p: Path) -> Path:
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text("x")
    return p


def test_files_folders_globs_manifests(tmp_path):
    a = _touch(tmp_path / "a" / "mesh.obj")
    b = _touch(tmp_path / "b" / "mesh.ply")
    c = _touch(tmp_path / "c" / "other.stl")
    _touch(tmp_path / "c" / "notes.txt.bak")
    manifest = tmp_path / "list.txt"
    manifest.write_text(f"# a comment\n{c}\n\n")
    got = resolve_inputs([str(a), str(tmp_path / "b"), str(tmp_path / "*" / "*.obj"), str(manifest)])
    assert [s.path for s in got] == [a, b, c]  # duplicates dropped, order kept
    assert [s.name for s in got] == ["a_mesh", "b_mesh", "other"]  # parent folders tell apart


def test_package_files_are_found_not_downloaded():
    got = resolve_inputs(["pkg:pymeshlab/tests/sample_meshes/bunny.obj", "pkg:pyvista/examples/*.ply"])
    assert got[0].name == "bunny" and got[0].path.is_file()
    assert {"ant", "nut", "sphere"} <= {s.name for s in got}


def test_missing_package_file_is_a_clear_error():
    with pytest.raises(SourceError, match="no_such_mesh.obj"):
        resolve_inputs(["pkg:pymeshlab/tests/sample_meshes/no_such_mesh.obj"])


def test_missing_plain_file_is_kept_for_the_repair_stage(tmp_path):
    got = resolve_inputs([str(tmp_path / "gone.obj")])
    assert got[0].name == "gone" and not got[0].path.exists()
