"""render_turntable writes every output, atomically, with consistent statistics."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_tracer import SPHERE_R, bake

from sdfbake.pipeline.config import RenderConfig
from sdfbake.renderer.turntable import render_turntable, stored_bounds


@pytest.fixture(scope="module")
def grid():
    return bake(lambda p: np.linalg.norm(p - 0.1, axis=1) - SPHERE_R, 64, bits=8)


def test_turntable_outputs(tmp_path, grid):
    OpenImageIO = pytest.importorskip("OpenImageIO")
    calls = []
    cfg = RenderConfig(frames=4, size=64, mode="frustum", ambient_occlusion=True)
    report = render_turntable(grid, tmp_path, cfg, threads=2, progress=lambda i, n: calls.append((i, n)))
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]
    for i in range(4):
        assert (tmp_path / f"frame_{i:03d}.png").stat().st_size > 0
    for name in ("contact_sheet.png", "turntable.gif", "queries_heatmap.png", "render.json"):
        assert (tmp_path / name).stat().st_size > 0
    assert not list(tmp_path.glob(".*"))  # no temporary files left
    on_disk = json.loads((tmp_path / "render.json").read_text())
    assert on_disk["frames"] == 4 and len(on_disk["per_frame"]) == 4
    assert sum(on_disk["histogram"]) == 4 * 64 * 64
    img = OpenImageIO.ImageInput.open(str(tmp_path / "frame_000.exr"))
    spec = img.spec()
    names = list(spec.channelnames)  # EXR stores channels in its own order: look them up by name
    assert sorted(names) == sorted(["R", "G", "B", "Z", "N.x", "N.y", "N.z", "queries"])
    px = img.read_image(OpenImageIO.FLOAT)
    img.close()
    z = px[..., names.index("Z")]
    assert np.isfinite(z).any() and np.isinf(z).any()
    assert report["means"]["pixel_queries_per_pixel"] > 0


def test_stored_bounds_cover_the_sphere(grid):
    lo, hi = stored_bounds(grid)
    assert (lo <= 0.1 - SPHERE_R).all() and (hi >= 0.1 + SPHERE_R).all()
