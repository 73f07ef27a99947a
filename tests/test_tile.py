"""Stage 3 (pipeline/tile.py): quantization error, sign keeping, far-field rounding, the file."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import quantize_reference
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from sdfbake.pipeline import tile
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.sdf import build_sparse

# ---- a sparse exact SDF of a sphere -----------------------------------------------------------------


def sphere_distance(points: np.ndarray, centre, radius: float) -> np.ndarray:
    return (
        np.linalg.norm(np.asarray(points, dtype=np.float64) - np.asarray(centre), axis=-1) - radius
    )


def sphere_sparse(
    n: int,
    centre=(0.51, 0.49, 0.503),
    radius: float = 0.37,
    band_voxels: float = 3.0,
    far_min_step_voxels: float = 8.0,
):
    """The exact sparse SDF of a sphere in the canonical cube (stage 2's ``build_sparse``)."""
    return build_sparse(
        lambda p: sphere_distance(p, centre, radius),
        n,
        band_voxels=band_voxels,
        far_min_step_voxels=far_min_step_voxels,
    )


def world_matrix(scale: float = 2.5, translation=(-1.0, 0.5, 3.0)) -> np.ndarray:
    m = np.diag([scale, scale, scale, 1.0])
    m[:3, 3] = translation
    return m


def dequantize(tensors: dict[str, np.ndarray]) -> np.ndarray:
    q = tensors["brick_data"].astype(np.float64)
    return (
        tensors["brick_offset"].astype(np.float64)[:, None, None, None]
        + tensors["brick_scale"].astype(np.float64)[:, None, None, None] * q
    )


@pytest.fixture(scope="module")
def sphere64():
    return sphere_sparse(64)


# ---- quantization -----------------------------------------------------------------------------------


@pytest.mark.parametrize("bits, bound", [(8, 0.1), (16, 1e-3)])
def test_quantization_error_measured_and_within_budget(sphere64, bits, bound):
    s = 2.5
    tensors, meta, report = tile.quantize(sphere64, bits, world_matrix(s))
    h = s / 64
    exact = sphere64.brick_values.astype(np.float64) * s
    err = np.abs(dequantize(tensors) - exact) / h
    # the report is what an independent dequantization measures
    assert report.quant_max_error_voxels == pytest.approx(err.max(), rel=1e-12)
    assert report.quant_rms_error_voxels == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-9)
    assert report.quant_max_error_voxels <= bound
    # nearest-code rounding: within half a code step of every brick
    half_step = tensors["brick_scale"].astype(np.float64) / 2 / h
    assert (err.reshape(len(err), -1).max(axis=1) <= half_step * (1 + 1e-6) + 1e-12).all()
    assert report.surface_shift_max_voxels <= bound
    assert report.edge_crossing_shift_max_voxels <= bound
    assert report.sign_errors == 0
    assert ((exact < 0) == (dequantize(tensors) < 0)).all()
    assert tensors["brick_data"].dtype == (np.uint8 if bits == 8 else np.uint16)
    assert float(meta["quant_max_error_voxels"]) == report.quant_max_error_voxels
    assert float(meta["surface_shift_max_voxels"]) == report.surface_shift_max_voxels
    assert report.sign_change_edges > 1000


def test_surface_shift_against_slow_edge_loop(sphere64):
    """The vectorised shift equals an obvious loop over the edges of a few bricks."""
    s = 1.0
    sub = list(range(0, sphere64.brick_values.shape[0], 23))
    tensors, _, _ = tile.quantize(sphere64, 8, world_matrix(s))
    exact = sphere64.brick_values.astype(np.float64)[sub] * s
    deq = dequantize(tensors)[sub]
    h = s / 64
    normal = edge = 0.0
    for b in range(len(sub)):
        for i, j, k in np.ndindex(9, 9, 9):
            for di, dj, dk in ((1, 0, 0), (0, 1, 0), (0, 0, 1)):
                i1, j1, k1 = i + di, j + dj, k + dk
                if max(i1, j1, k1) > 8:
                    continue
                a0, a1 = exact[b, i, j, k], exact[b, i1, j1, k1]
                if (a0 < 0) == (a1 < 0):
                    continue
                b0, b1 = deq[b, i, j, k], deq[b, i1, j1, k1]
                shift = abs(b0 / (b0 - b1) - a0 / (a0 - a1))
                normal = max(normal, shift * abs(a1 - a0) / h)
                if abs(a1 - a0) >= 0.5 * h:
                    edge = max(edge, shift)
    values = exact.reshape(len(sub), -1)
    _, _, _, st = tile.quantize_bricks(values, 8, voxel_size=h)
    assert st["shift_normal"] == pytest.approx(normal, rel=1e-12)
    assert st["shift_edge"] == pytest.approx(edge, rel=1e-12)
    assert 0 < normal < 0.1 and 0 < edge < 0.1


def same_as_reference(values, codes, offset, scale, st, code_max, h=1.0):
    """The compiled quantizer equals the numpy statement of it, bit for bit (sums to rounding)."""
    q, off, sc, fixes = quantize_reference.quantize_bricks(values.astype(np.float64), code_max)
    np.testing.assert_array_equal(codes.astype(np.int64), q)
    assert offset.tobytes() == off.tobytes() and scale.tobytes() == sc.tobytes()
    acc = quantize_reference.ErrorAccumulator(h)
    acc.add(values.astype(np.float64), off, sc, q, fixes)
    ref = acc.stats()
    assert st["sum_sq"] == pytest.approx(ref.pop("sum_sq"), rel=1e-9, abs=1e-300)
    assert {k: st[k] for k in ref} == ref


def test_compiled_quantizer_matches_the_numpy_reference(sphere64):
    rng = np.random.default_rng(3)
    vals = np.asarray(sphere64.brick_values).reshape(len(sphere64.brick_values), -1)
    for bits, scale in ((8, 1.0), (16, 2.5), (8, 1e-4)):
        codes, offset, sc, st = tile.quantize_bricks(vals, bits, scale, voxel_size=scale / 64)
        same_as_reference(vals.astype(np.float64) * scale, codes, offset, sc, st, (1 << bits) - 1, scale / 64)
    noisy = rng.normal(0, 0.01, (50, 729))
    noisy[::7] = 2.0**-8  # flat bricks (a value float32 holds exactly)
    codes, offset, sc, st = tile.quantize_bricks(noisy, 8, voxel_size=1 / 64)
    same_as_reference(noisy, codes, offset, sc, st, 255, 1 / 64)
    assert st["flat"] == 8 and st["sign_errors"] == 0


@settings(max_examples=150, deadline=None)
@given(
    hnp.arrays(np.float64, (3, 729), elements=st.floats(-1.0, 1.0, allow_subnormal=False)),
    st.sampled_from([1e-9, 1e-4, 1.0, 1e3]),
    st.sampled_from([255, 65535]),
)
def test_quantize_bricks_keeps_signs_and_brackets(values, magnitude, code_max):
    values = values * magnitude
    values[:, :5] = [0.0, -0.0, 1e-30, -1e-30, 5e-8 * magnitude]  # values on the knife edge
    codes, offset, scale, st = tile.quantize_bricks(values, 8 if code_max == 255 else 16)
    same_as_reference(values, codes, offset, scale, st, code_max)
    codes = codes.astype(np.int64)
    assert codes.min() >= 0 and codes.max() <= code_max
    deq = offset.astype(np.float64)[:, None] + scale.astype(np.float64)[:, None] * codes
    assert ((values < 0) == (deq < 0)).all()
    err = np.abs(deq - values)
    assert (err <= scale.astype(np.float64)[:, None] * (1 + 1e-6) + 1e-300).all()


def test_flat_brick_has_zero_scale():
    values = np.full((2, 729), -0.25)
    values[1] = 0.125
    codes, offset, scale, st = tile.quantize_bricks(values, 8)
    assert (scale == 0).all() and (codes == 0).all() and st["fixes"] == 0 and st["flat"] == 2
    assert offset.tolist() == [-0.25, 0.125]


def test_float16_toward_zero_is_conservative():
    rng = np.random.default_rng(7)
    v = np.concatenate(
        [
            rng.normal(0, 1, 5000) * 10.0 ** rng.integers(-6, 6, 5000),
            [np.inf, -np.inf, 0.0, 7e4, -1e9, 65504.0, 1e-9],
        ]
    )
    out = tile.float16_toward_zero(v)
    assert out.dtype == np.float16
    o = out.astype(np.float64)
    assert (np.abs(o) <= np.abs(v)).all()
    assert (np.sign(o[o != 0]) == np.sign(v[o != 0])).all()
    assert np.isposinf(o[-7]) and np.isneginf(o[-6])
    assert o[-4] == 65504.0 and o[-3] == -65504.0
    # the closest float16 toward zero: the next one away from zero is beyond |v|
    finite = np.isfinite(v) & (np.abs(o) < 65504) & (v != 0)
    away = np.nextafter(out[finite], np.where(v[finite] > 0, np.inf, -np.inf).astype(np.float16))
    assert (np.abs(away.astype(np.float64)) > np.abs(v[finite])).all()
    f32 = tile.float32_toward_zero(v).astype(np.float64)
    assert (np.abs(f32) <= np.abs(v)).all() and np.isposinf(f32[-7])


def test_far_field_in_world_units_and_conservative(sphere64):
    s = 3.0
    tensors, _, _ = tile.quantize(sphere64, 8, world_matrix(s))
    far = sphere64.node_child < 0
    nv, ref = (
        tensors["node_value"].astype(np.float64)[far],
        sphere64.node_value.astype(np.float64)[far] * s,
    )
    assert (np.abs(nv) <= np.abs(ref)).all() and (np.sign(nv) == np.sign(ref)).all()
    assert np.allclose(nv[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=2e-3)
    assert (tensors["node_value"][~far] == 0).all()
    tv = tensors["tile_value"].astype(np.float64)
    tref = sphere64.tile_value.astype(np.float64) * s
    assert (np.abs(tv) <= np.abs(tref)).all() and np.allclose(tv, tref, rtol=1e-6)


def test_metadata_complete_and_typed(sphere64):
    m = world_matrix(2.0, (0.25, -0.5, 1.0))
    _, meta, _ = tile.quantize(sphere64, 8, m, source_sha256="ab" * 32, source_name="ball.obj")
    from sdfbake.pipeline.grid import REQUIRED_METADATA

    doc = (Path(__file__).parents[1] / "docs" / "FORMAT.md").read_text()
    for key in REQUIRED_METADATA:  # every key the loader requires, written by the tile stage
        assert isinstance(meta[key], str), key
        assert f"`{key}`" in doc, f"{key} is not documented in docs/FORMAT.md"
    assert meta["format"] == "sdfbake-grid" and meta["format_version"] == "1"
    assert json.loads(meta["resolution"]) == 64 and json.loads(meta["bits"]) == 8
    assert json.loads(meta["voxel_size"]) == 2.0 / 64
    assert json.loads(meta["origin"]) == [0.25, -0.5, 1.0]
    assert np.array_equal(np.array(json.loads(meta["world_from_canonical"])), m)
    assert json.loads(meta["band_voxels"]) == 3.0
    assert meta["source_name"] == "ball.obj" and meta["created_by"].startswith("sdfbake ")


@pytest.mark.parametrize(
    "bad",
    [
        np.diag([1.0, 2.0, 1.0, 1.0]),
        np.diag([-1.0, -1.0, -1.0, 1.0]),
        np.eye(3),
        np.array([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float),
    ],
)
def test_refuses_non_uniform_transforms(sphere64, bad):
    with pytest.raises(tile.TileInputError, match="world_from_canonical"):
        tile.quantize(sphere64, 8, bad)


def test_refuses_inconsistent_sparse(sphere64):
    import dataclasses

    bad = dataclasses.replace(sphere64, brick_values=sphere64.brick_values.copy())
    bad.brick_values[0, 0, 0, 0] = np.nan
    with pytest.raises(tile.TileInputError, match="non-finite"):
        tile.quantize(bad, 8, world_matrix())
    bad = dataclasses.replace(sphere64, brick_coord=sphere64.brick_coord[::-1].copy())
    with pytest.raises(tile.TileInputError, match="brick_coord"):
        tile.quantize(bad, 8, world_matrix())
    with pytest.raises(tile.TileInputError, match="bits"):
        tile.quantize(sphere64, 12, world_matrix())


# ---- the file ---------------------------------------------------------------------------------------


def test_file_layout_checksum_and_determinism(sphere64, tmp_path):
    from safetensors.numpy import load_file

    tensors, meta, _ = tile.quantize(sphere64, 8, world_matrix())
    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    tile.write_grid(a, tensors, meta)
    again, meta2, _ = tile.quantize(sphere64, 8, world_matrix())
    tile.write_grid(b, again, meta2)
    raw = a.read_bytes()
    assert raw == b.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    assert n % 8 == 0
    header = json.loads(raw[8 : 8 + n])
    assert hashlib.sha256(raw[8 + n :]).hexdigest() == header["__metadata__"]["data_sha256"]
    assert header["__metadata__"]["data_sha256"] == meta["data_sha256"]
    on_disk = tile.file_tensors(tensors)
    for name, info in header.items():
        if name != "__metadata__":
            assert (8 + n + info["data_offsets"][0]) % on_disk[name].dtype.itemsize == 0, name
    loaded = load_file(a)
    assert sorted(loaded) == sorted(on_disk)
    for name, arr in on_disk.items():
        assert loaded[name].dtype == arr.dtype and np.array_equal(loaded[name], arr), name
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_bytes_per_stored_brick_voxel_at_128(tmp_path):
    sparse = sphere_sparse(128)
    (tmp_path / "ball.obj").write_text("v 0 0 0\n")
    report = tile.tile_file(
        sparse, tmp_path / "sdf.safetensors", world_matrix(), 8, tmp_path / "ball.obj"
    )
    size = (tmp_path / "sdf.safetensors").stat().st_size
    per_voxel = size / (report["n_bricks"] * 512)
    assert report["bytes_per_brick_voxel"] == pytest.approx(per_voxel)
    assert per_voxel <= 1.5, per_voxel
    assert report["quant_max_error_voxels"] <= 0.1 and report["surface_shift_max_voxels"] <= 0.1


def test_tile_file_adapter(sphere64, tmp_path):
    src = tmp_path / "ball.obj"
    src.write_bytes(b"v 0 0 0\n")
    out = tmp_path / "out" / "sdf.safetensors"
    report = tile.tile_file(sphere64, out, world_matrix(), 16, src)
    header_len = int.from_bytes(out.read_bytes()[:8], "little")
    meta = json.loads(out.read_bytes()[8 : 8 + header_len])["__metadata__"]
    assert meta["source_sha256"] == hashlib.sha256(b"v 0 0 0\n").hexdigest()
    assert meta["source_name"] == "ball.obj" and meta["bits"] == "16"
    assert report["bytes"] == out.stat().st_size and report["bits"] == 16
    json.dumps(report)  # the workflow records it as JSON
    with pytest.raises(BakeError, match="tile: cannot read the source mesh"):
        tile.tile_file(sphere64, out, world_matrix(), 8, tmp_path / "missing.obj")
    with pytest.raises(BakeError, match="tile: .*uniform scale"):
        tile.tile_file(sphere64, out, np.diag([1.0, 2.0, 1.0, 1.0]), 8, src)
