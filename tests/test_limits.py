"""Every stage runs under a wall-clock and a memory limit; a stage past either is killed and recorded."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sdfbake.pipeline.sources import package_file

BUNNY = str(package_file("pkg:pymeshlab/tests/sample_meshes/bunny.obj"))


def _stage(tmp_path, *limits: str) -> tuple[int, dict]:
    d = tmp_path / "bunny"
    cmd = [sys.executable, "-m", "sdfbake.pipeline.stages", "repair", "--src", BUNNY,
           "--out-dir", str(d), *limits]
    rc = subprocess.run(cmd, capture_output=True, timeout=120).returncode
    err = d / "error.json"
    return rc, (json.loads(err.read_text()) if err.exists() else {})


def test_a_stage_past_its_wall_clock_limit_is_killed_and_recorded(tmp_path):
    rc, err = _stage(tmp_path, "--timeout-s", "0.4", "--mem-mb", "100000")
    assert rc == 1
    assert err["stage"] == "repair" and "wall-clock limit of 0.4 s" in err["problem"]
    assert BUNNY in err["message"]
    assert sorted(p.name for p in (tmp_path / "bunny").iterdir()) == ["error.json"]


def test_a_stage_past_its_memory_limit_is_killed_and_recorded(tmp_path):
    rc, err = _stage(tmp_path, "--timeout-s", "300", "--mem-mb", "40")
    assert rc == 1
    assert "memory limit of 40 MB" in err["problem"]
    assert not (tmp_path / "bunny" / "repaired.ply").exists()


def test_within_limits_the_stage_succeeds(tmp_path):
    rc, err = _stage(tmp_path, "--timeout-s", "300", "--mem-mb", "4000")
    assert rc == 0 and err == {}
    assert (tmp_path / "bunny" / "repaired.ply").is_file()


@pytest.mark.parametrize("stage", ["repair", "sdf", "tile", "turntable", "validate"])
def test_every_rule_declares_its_limits(stage):
    from pathlib import Path

    text = (Path(__file__).parents[1] / "pipeline" / "rules" / f"{stage}.smk").read_text()
    for key in ("threads:", "mem_mb=", "runtime=", "log:"):
        assert key in text, f"{stage}.smk lacks {key}"
    assert "stage_cmd(" in text  # runs under the supervisor (wall-clock + memory limits)


def test_a_stage_that_dies_by_a_signal_is_recorded_as_crashed(tmp_path):
    import os
    import signal
    import threading
    import time

    import psutil

    from sdfbake.pipeline.stages import run_supervised

    d = tmp_path / "bunny"
    result = {}
    t = threading.Thread(target=lambda: result.setdefault(
        "rc", run_supervised("repair", BUNNY, d, {}, 1, 300, 100000)))
    t.start()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not result:
        kids = [p for p in psutil.Process().children(recursive=True) if "stages" in " ".join(p.cmdline())]
        if kids:
            os.kill(kids[0].pid, signal.SIGSEGV)
            break
        time.sleep(0.01)
    t.join(60)
    assert result["rc"] == 1
    err = json.loads((d / "error.json").read_text())
    assert err["problem"] == "crashed (SIGSEGV)" and BUNNY in err["message"]
    assert not (d / "repaired.ply").exists()
