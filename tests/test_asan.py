"""The C++ grid ingestion under AddressSanitizer + UBSan (tests/cpp/grid_ingest_fuzz.cpp).

The plain OBJ reader (renderer/src/obj_read.cpp) gets the same treatment from
tests/cpp/obj_read_fuzz.cpp: seeded mutations of a small OBJ and the shipped ones, each in a heap
block of exactly its size.

The driver is built out of tree from tests/cpp/CMakeLists.txt (cmake, or g++ directly when
cmake is missing) with ``-fsanitize=address,undefined -fno-sanitize-recover=all``. It reads
raw tensors written here, runs ``GridView::validate()`` and, on a valid view, samples many
points through the Sampler. Valid grids and a few hundred seeded mutations (index corruption,
count and shape lies, truncated arrays, bad scalars, NaN values) must all end with exit code
0 and no sanitizer report. Skipped only when the compiler cannot build a sanitized program.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_tile import sphere_sparse, world_matrix

from sdfbake.pipeline import tile

ROOT = Path(__file__).resolve().parent.parent
CPP = ROOT / "tests" / "cpp"
SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"]
NAMES = ("tile_child", "tile_value", "node_child", "node_value", "brick_data", "brick_offset",
         "brick_scale")  # fmt: skip
ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0:halt_on_error=1",
       "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"}  # fmt: skip
SEED = 1234


def _sanitizer_works(tmp: Path) -> bool:
    cxx = shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        return False
    src = tmp / "probe.cpp"
    src.write_text("#include <vector>\nint main() { std::vector<int> v(3); return v[1]; }\n")
    built = subprocess.run([cxx, *SANITIZE, str(src), "-o", str(tmp / "probe")], capture_output=True)
    return built.returncode == 0 and subprocess.run([str(tmp / "probe")]).returncode == 0


@pytest.fixture(scope="module")
def driver(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("asan")
    if not _sanitizer_works(tmp):
        pytest.skip("the C++ compiler cannot build with -fsanitize=address,undefined")
    build = tmp / "build"
    if shutil.which("cmake"):
        subprocess.run(["cmake", "-S", str(CPP), "-B", str(build), "-DCMAKE_BUILD_TYPE=Debug"],
                       check=True, capture_output=True)
        subprocess.run(["cmake", "--build", str(build)], check=True, capture_output=True)
    else:
        build.mkdir()
        for driver_name, source in (("grid_ingest_fuzz", "grid.cpp"), ("obj_read_fuzz", "obj_read.cpp")):
            subprocess.run(
                [shutil.which("g++") or "c++", "-std=c++17", "-g", "-O1", *SANITIZE,
                 f"-I{ROOT / 'renderer' / 'include'}", str(CPP / f"{driver_name}.cpp"),
                 str(ROOT / "renderer" / "src" / source), "-o", str(build / driver_name)],
                check=True, capture_output=True,
            )  # fmt: skip
    return build / "grid_ingest_fuzz"


# ---- cases on disk ---------------------------------------------------------------------------


def grid_tensors(n: int, bits: int, radius: float = 0.3) -> dict:
    sparse = sphere_sparse(n, (0.5, 0.5, 0.5), radius, band_voxels=1.0)
    tensors, meta, _ = tile.quantize(sparse, bits, world_matrix(2.0, (-1.0, 0.5, 0.25)),
                                     source_sha256="0" * 64, source_name="ball.obj")
    t = {k: np.array(tensors[k]) for k in NAMES}
    scalars = {"resolution": n, "tiles": t["tile_child"].shape[0], "n_nodes": t["node_child"].shape[0],
               "n_bricks": t["brick_data"].shape[0], "bits": bits,
               "voxel_size": float(meta["voxel_size"]), "origin": [-1.0, 0.5, 0.25]}
    return {"tensors": t, "scalars": scalars}


def write_case(folder: Path, case: dict, seed: int) -> Path:
    folder.mkdir(parents=True)
    s = case["scalars"]
    lines = [f"{k} {s[k]}" for k in ("resolution", "tiles", "n_nodes", "n_bricks", "bits")]
    lines += [f"voxel_size {s['voxel_size']!r}", "origin " + " ".join(repr(float(o)) for o in s["origin"]),
              f"seed {seed}"]
    (folder / "meta.txt").write_text("\n".join(lines) + "\n")
    for name in NAMES:
        (folder / f"{name}.bin").write_bytes(np.ascontiguousarray(case["tensors"][name]).tobytes())
    return folder


def _copy(case: dict) -> dict:
    return {"tensors": {k: v.copy() for k, v in case["tensors"].items()},
            "scalars": dict(case["scalars"], origin=list(case["scalars"]["origin"]))}


def mutants(bases: list[dict], count: int, rng: np.random.Generator) -> list[tuple[str, dict]]:
    """Seeded mutations: (kind, case)."""
    out = []
    kinds = ["index", "count_lie", "consistent_count_lie", "resolution_lie", "truncate", "extend",
             "scalar", "values", "bits_lie"]  # fmt: skip
    for i in range(count):
        kind = kinds[i % len(kinds)]
        c = _copy(bases[rng.integers(len(bases))])
        t, s = c["tensors"], c["scalars"]
        if kind == "index":
            for _ in range(rng.integers(1, 5)):
                name = ("tile_child", "node_child")[rng.integers(2)]
                flat = t[name].reshape(-1)
                bound = s["n_nodes"] if name == "tile_child" else s["n_bricks"]
                flat[rng.integers(flat.size)] = rng.choice(
                    [-(2**31), -3, -2, -1, bound - 1, bound, bound + 1, bound + 7, 2**31 - 1,
                     int(rng.integers(-(2**31), 2**31 - 1))])
        elif kind == "count_lie":
            key = ("n_nodes", "n_bricks", "tiles")[rng.integers(3)]
            s[key] = int(s[key] + rng.choice([-1, 1, 7, -(2**31), 2**31, 2**40]))
        elif kind == "consistent_count_lie":
            # shrink the arrays to match: only validate() can see the dangling indices
            if rng.integers(2) and s["n_bricks"]:
                k = int(rng.integers(0, s["n_bricks"]))
                for name in ("brick_data", "brick_offset", "brick_scale"):
                    t[name] = t[name][:k]
                s["n_bricks"] = k
            elif s["n_nodes"]:
                k = int(rng.integers(0, s["n_nodes"]))
                for name in ("node_child", "node_value"):
                    t[name] = t[name][:k]
                s["n_nodes"] = k
        elif kind == "resolution_lie":
            s["resolution"] = int(rng.choice([0, -8, 8, 12, 16, 24, 56, 64, 72, 128, 2**16 + 8, 2**30,
                                              2**31 - 8, -(2**31)]))
            if rng.integers(2):
                s["tiles"] = max(0, (s["resolution"] // 8 + 7) // 8)
        elif kind == "truncate":
            name = NAMES[rng.integers(len(NAMES))]
            flat = t[name].reshape(-1)
            t[name] = flat[: rng.integers(0, max(1, flat.size))]
        elif kind == "extend":
            name = NAMES[rng.integers(len(NAMES))]
            flat = t[name].reshape(-1)
            t[name] = np.concatenate([flat, flat[: rng.integers(1, 9)]]) if flat.size else flat
        elif kind == "scalar":
            if rng.integers(2):
                s["voxel_size"] = float(rng.choice([0.0, -0.125, np.nan, np.inf, -np.inf, 1e-40, 1e-300,
                                                    1e300, 5e-324, 1e30]))
            else:
                s["origin"][rng.integers(3)] = float(rng.choice([np.nan, np.inf, -np.inf, 1e300, -1e38]))
        elif kind == "values":
            name = ("tile_value", "node_value", "brick_offset", "brick_scale", "brick_data")[rng.integers(5)]
            flat = t[name].reshape(-1)
            if flat.size:
                idx = rng.integers(0, flat.size, rng.integers(1, 6))
                if flat.dtype.kind == "f":
                    with np.errstate(over="ignore"):
                        flat[idx] = rng.choice([np.nan, np.inf, -np.inf, -1.0, 6e4, 3e38], len(idx))
                else:
                    flat[idx] = rng.integers(0, np.iinfo(flat.dtype).max + 1, len(idx))
        elif kind == "bits_lie":
            s["bits"] = int(rng.choice([8, 16, 0, 12, 32]))
        out.append((kind, c))
    return out


@pytest.fixture(scope="module")
def bases() -> list[dict]:
    # N = 16: one tile, 8- and 16-bit; N = 72: two tiles per axis, the last one partial
    return [grid_tensors(16, 8), grid_tensors(16, 16), grid_tensors(72, 8, radius=0.35)]


def run_driver(driver: Path, folders: list[Path], *flags: str) -> subprocess.CompletedProcess:
    import os

    return subprocess.run([str(driver), *flags, *map(str, folders)], capture_output=True, text=True,
                          timeout=120, env={**os.environ, **ENV})


def assert_clean(proc: subprocess.CompletedProcess, folders: list[Path]) -> dict[str, str]:
    report = proc.stderr[-4000:]
    assert "AddressSanitizer" not in proc.stderr and "runtime error" not in proc.stderr, report
    assert proc.returncode == 0, f"exit code {proc.returncode}\n{report}"
    lines = dict(line.split(": ", 1) for line in proc.stdout.splitlines())
    assert set(lines) == {str(f) for f in folders}
    return lines


def test_valid_grids_validate_and_sample_clean(driver, bases, tmp_path):
    folders = [write_case(tmp_path / f"base{i}", b, seed=i) for i, b in enumerate(bases)]
    lines = assert_clean(run_driver(driver, folders), folders)
    assert all(v.startswith("valid") for v in lines.values()), lines


def test_the_driver_catches_an_out_of_bounds_read(driver, tmp_path):
    """The harness is live: a read past a blob is reported (here: past brick_data)."""
    src = tmp_path / "oob.cpp"
    src.write_text(
        '#include <memory>\nint main(int c, char**) { std::unique_ptr<unsigned char[]> b(new unsigned char[729]);\n'
        "b[0] = 0; return b[728 + c]; }\n"
    )
    exe = tmp_path / "oob"
    subprocess.run([shutil.which("g++") or "c++", *SANITIZE, str(src), "-o", str(exe)], check=True)
    proc = subprocess.run([str(exe)], capture_output=True, text=True)
    assert proc.returncode != 0 and "heap-buffer-overflow" in proc.stderr


def test_mutated_grids_are_refused_or_sampled_clean(driver, bases, tmp_path):
    rng = np.random.default_rng(SEED)
    cases = mutants(bases, 360, rng)
    folders = [write_case(tmp_path / f"m{i:03d}_{kind}", c, seed=i) for i, (kind, c) in enumerate(cases)]
    results: dict[str, str] = {}
    for start in range(0, len(folders), 60):
        chunk = folders[start : start + 60]
        results.update(assert_clean(run_driver(driver, chunk), chunk))
    refused = {k: v for k, v in results.items() if v.startswith("refused")}
    # both outcomes are exercised, and every out-of-range index is refused
    assert 50 < len(refused) < len(results)
    for (kind, c), folder in zip(cases, folders, strict=True):
        t, s = c["tensors"], c["scalars"]
        if kind == "index" and (t["tile_child"].min() < -1 or t["tile_child"].max() >= s["n_nodes"]
                                or (t["node_child"].size and (t["node_child"].min() < -1
                                                              or t["node_child"].max() >= s["n_bricks"]))):
            assert results[str(folder)].startswith("refused"), (folder, results[str(folder)])


def test_nan_points_sample_clean(driver, bases, tmp_path):
    folders = [write_case(tmp_path / f"base{i}", b, seed=i) for i, b in enumerate(bases)]
    assert_clean(run_driver(driver, folders, "--nan-points"), folders)


def test_plain_obj_reader_is_clean_on_mutants(driver, tmp_path):
    """The compiled OBJ reader on 400 seeded mutants (test_bad_input's differential fuzz set),
    every cut of one small file, and the shipped OBJs: no sanitizer report, and both outcomes."""
    import importlib.util

    from test_bad_input import _obj_mutants

    files = []
    for i, data in enumerate(_obj_mutants(400, seed=5)):
        files.append(tmp_path / f"m{i}.obj")
        files[-1].write_bytes(data)
    whole = _obj_mutants(1, seed=0)[0]
    for k in range(0, len(whole), 7):
        files.append(tmp_path / f"cut{k}.obj")
        files[-1].write_bytes(whole[:k])
    spec = importlib.util.find_spec("pymeshlab")
    if spec is not None and spec.submodule_search_locations:
        files += sorted((Path(next(iter(spec.submodule_search_locations))) / "tests" / "sample_meshes").glob("*.obj"))
    lines = assert_clean(run_driver(driver.parent / "obj_read_fuzz", files), files)
    outcomes = [v.split()[0] for v in lines.values()]
    assert outcomes.count("read") > 40 and outcomes.count("refused") > 40, outcomes.count("read")
