"""Unit tests of the tracer's pure pieces in C++ (tests/cpp/tracer_units.cpp).

The exact cell solve (both interpolants, against a dense double reference and against affine
fields' closed-form roots), the Bernstein no-root test, the brick lattice's distance transforms
(against brute force, exactly), the image pool and the sampler's four-point lookup (bit for bit
the one-point one). Built out of tree from tests/cpp/CMakeLists.txt
(target tracer_units; g++ directly when cmake is missing) with AddressSanitizer and UBSan, like
the grid ingestion's driver (test_asan.py). ``--self-test`` feeds every checker wrong answers on
purpose, so each test is shown able to fail. Skipped only when the compiler cannot build a
sanitized program or TBB is missing.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CPP = ROOT / "tests" / "cpp"
SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"]
ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0:halt_on_error=1",
       "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"}  # fmt: skip
TESTS = {"cell_solve_trilinear", "cell_solve_tetrahedral", "cell_solve_plane_trilinear",
         "cell_solve_plane_tetrahedral", "no_root", "distance_transform_1d", "squared_box_gaps",
         "image_pool", "value4"}  # fmt: skip


@pytest.fixture(scope="module")
def units(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("tracer_units")
    cxx = shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        pytest.skip("no C++ compiler")
    probe = tmp / "probe.cpp"
    probe.write_text("#include <vector>\nint main() { std::vector<int> v(3); return v[1]; }\n")
    if subprocess.run([cxx, *SANITIZE, str(probe), "-o", str(tmp / "probe")], capture_output=True).returncode:
        pytest.skip("the C++ compiler cannot build with -fsanitize=address,undefined")
    build = tmp / "build"
    if shutil.which("cmake"):
        subprocess.run(["cmake", "-S", str(CPP), "-B", str(build), "-DCMAKE_BUILD_TYPE=Debug"],
                       check=True, capture_output=True)
        built = subprocess.run(["cmake", "--build", str(build), "--target", "tracer_units"],
                               capture_output=True, text=True)
        if built.returncode and "No rule to make target" in built.stdout + built.stderr:
            pytest.skip("TBB not found (tests/cpp/CMakeLists.txt defines tracer_units only with it)")
        assert built.returncode == 0, built.stdout[-4000:] + built.stderr[-4000:]
    else:
        build.mkdir()
        subprocess.run(
            [cxx, "-std=c++17", "-g", "-O1", *SANITIZE, f"-I{ROOT / 'renderer' / 'include'}",
             f"-I{ROOT / 'renderer' / 'src'}", str(CPP / "tracer_units.cpp"),
             str(ROOT / "renderer" / "src" / "image_pool.cpp"), str(ROOT / "renderer" / "src" / "grid.cpp"), "-ltbb", "-o", str(build / "tracer_units")],
            check=True, capture_output=True,
        )  # fmt: skip
    return build / "tracer_units"


def run(units: Path, *flags: str) -> dict[str, str]:
    """{test name: 'PASS …' or 'FAIL …'} from one run; no sanitizer report, every test reported."""
    proc = subprocess.run([str(units), *flags], capture_output=True, text=True, timeout=300,
                          env={**os.environ, **ENV})
    assert "AddressSanitizer" not in proc.stderr and "runtime error" not in proc.stderr, proc.stderr[-4000:]
    lines = {}
    for line in proc.stdout.splitlines():
        verdict, rest = line.split(" ", 1)
        name, detail = rest.split(": ", 1)
        lines[name] = f"{verdict} {detail}"
    assert set(lines) == TESTS, proc.stdout
    return lines


def test_pure_pieces_match_their_references(units):
    lines = run(units)
    failed = {k: v for k, v in lines.items() if not v.startswith("PASS")}
    assert not failed, failed


def test_every_checker_rejects_wrong_answers(units):
    """--self-test: each test's checker is handed wrong answers and must reject them all."""
    lines = run(units, "--self-test")
    failed = {k: v for k, v in lines.items() if not v.startswith("PASS")}
    assert not failed, failed
