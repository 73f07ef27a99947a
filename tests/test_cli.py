"""The command line: interrupts, freshness, names, permissions, statuses, checks, progress, help."""

from __future__ import annotations

import csv
import fcntl
import io
import json
import os
import signal
import stat
import subprocess
import sys
import time
import unicodedata
from pathlib import Path

import psutil
import pytest
from meshes import icosphere, write_obj

from sdfbake.pipeline.sources import resolve_inputs, unique_names

SMALL_RENDER = "render: {frames: 4, size: 48}\nvalidate: {samples: 2000}\n"


def _sdfbake(*args: str, cwd: Path, umask: int | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "sdfbake.pipeline.cli", *args]
    pre = (lambda: os.umask(umask)) if umask is not None else None
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600,
                          preexec_fn=pre)


def _rows(out: Path) -> dict[str, dict]:
    return {r["name"]: r for r in csv.DictReader(open(out / "summary.csv", encoding="utf-8"))}


def _temporaries(out: Path) -> list[str]:
    return [str(p) for p in out.rglob(".*") if ".snakemake" not in p.parts
            and p.name not in (".sdfbake-config.yaml", ".sdfbake.lock", ".snakemake")]


def _ball(path: Path, subdivisions: int = 2, scale: float = 1.0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    V, F = icosphere(subdivisions)
    return write_obj(path, V * scale, F)


# ---- interrupts -------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("target", ["group", "sdfbake"])
def test_sigint_stops_every_process_writes_the_summary_and_the_rerun_finishes(tmp_path, target):
    meshes = tmp_path / "in"
    _ball(meshes / "a.obj", 6)  # 82k faces: each stage long enough to be interrupted in
    _ball(meshes / "b.obj", 6, 0.7)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sdfbake.pipeline.cli", "bake", str(meshes), "-o", str(out),
           "--resolution", "256", "--until", "tile", "-j", "2"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    root = psutil.Process(proc.pid)
    tree: list[psutil.Process] = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:  # wait for a stage after repair
        tree = root.children(recursive=True)
        stages = []  # a stage process leads its own session (a chain job's forks too)
        for p in tree:
            try:
                if "sdfbake.pipeline.stages" in p.cmdline() and os.getsid(p.pid) == p.pid:
                    stages.append(p)
            except (psutil.Error, ProcessLookupError):
                pass
        if stages and list(out.glob("*/provenance/repair.json")):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the bake ended before it could be interrupted"
    time.sleep(0.5)
    tree = root.children(recursive=True)  # the CLI's engine, shells, supervisors, stages
    assert len(tree) >= 3
    if target == "group":
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C on a terminal does
    else:
        os.kill(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 130, stdout + stderr
    assert "interrupted by SIGINT" in stdout and "Traceback" not in stderr
    time.sleep(5)
    alive = [p.pid for p in tree if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    assert alive == []
    assert _temporaries(out) == []
    assert not list((out / ".snakemake").glob("tmp*"))
    rows = _rows(out)
    assert set(rows) == {"a", "b"} and {r["status"] for r in rows.values()} <= {"interrupted"}
    rerun = _sdfbake("bake", str(meshes), "-o", str(out), "--resolution", "256", "--until",
                     "tile", "-j", "2", cwd=tmp_path)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert [r["status"] for r in _rows(out).values()] == ["stopped after tile"] * 2


def test_a_stage_supervisor_stops_its_stage_session_on_sigterm(tmp_path):
    """The supervisor's side: SIGTERM → the stage (own session) is stopped, nothing recorded."""
    src = _ball(tmp_path / "ball.obj", 4)
    d = tmp_path / "ball"
    cmd = [sys.executable, "-m", "sdfbake.pipeline.stages", "repair", "--src", str(src),
           "--out-dir", str(d), "--timeout-s", "300", "--mem-mb", "100000"]
    sup = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    kids: list[psutil.Process] = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not kids:
        kids = psutil.Process(sup.pid).children(recursive=True)
        time.sleep(0.02)
    sup.send_signal(signal.SIGTERM)
    assert sup.wait(10) == 128 + signal.SIGTERM
    time.sleep(0.5)
    assert not [k for k in kids if k.is_running() and k.status() != psutil.STATUS_ZOMBIE]
    assert not (d / "error.json").exists()  # interrupted is not failed
    assert _temporaries(d) == []


WARM_STAGE = """
import os, signal, sys, time
from pathlib import Path
from sdfbake.pipeline import stages

def misbehave(src, d, section, threads):
    what = section["what"]
    if what == "crash":
        os.kill(os.getpid(), signal.SIGSEGV)
    if what == "hang":
        time.sleep(60)
    if what == "grow":
        blob = bytearray(400 * 2**20)  # resident: bytearray zero-fills
        time.sleep(60)
    if what == "imports":
        print("warm" if "pymeshlab" in sys.modules else "cold", flush=True)

stages.warm_up(["repair"])
stages.STAGES["tile"] = (misbehave, "tile", "bake.json")
d = Path(sys.argv[1])
rc = stages.run_supervised("tile", "src.obj", d, {"what": sys.argv[2]}, 1, 2.0, 350,
                           log_file=d / "tile.log", warm=True)
print("rc", rc, flush=True)
"""


@pytest.mark.parametrize("what, problem", [
    ("crash", "crashed (SIGSEGV)"),
    ("hang", "exceeded the wall-clock limit of 2 s"),
    ("grow", "exceeded the memory limit of 350 MB"),
])
def test_a_forked_stage_is_supervised_like_a_fresh_one(tmp_path, what, problem):
    """A chain job's stages are forks of its warm process: a crash, the wall-clock limit and
    the memory limit are recorded the same way, and no stage process is left."""
    d = tmp_path / "m"
    d.mkdir()
    proc = subprocess.run([sys.executable, "-c", WARM_STAGE, str(d), what], capture_output=True,
                          text=True, timeout=60)
    assert "rc 1" in proc.stdout, proc.stdout + proc.stderr
    err = json.loads((d / "error.json").read_text())
    assert err["stage"] == "tile" and err["problem"].startswith(problem), err
    assert not [p for p in psutil.process_iter(["cmdline"]) if WARM_STAGE[:40] in " ".join(p.info["cmdline"] or [])]


def test_a_forked_stage_inherits_the_warm_imports(tmp_path):
    d = tmp_path / "m"
    d.mkdir()
    proc = subprocess.run([sys.executable, "-c", WARM_STAGE, str(d), "imports"], capture_output=True,
                          text=True, timeout=60)
    assert "rc 0" in proc.stdout, proc.stdout + proc.stderr
    assert (d / "tile.log").read_text().splitlines()[0] == "warm"  # the stage's output, in its log


# ---- freshness, --until, umask ------------------------------------------------------------------

@pytest.fixture(scope="module")
def rebaked(tmp_path_factory):
    """A full bake at 64³, then the same folder re-baked at 72³ with --until tile."""
    root = tmp_path_factory.mktemp("fresh")
    _ball(root / "in" / "ball.obj")
    cfg = root / "small.yaml"
    cfg.write_text(SMALL_RENDER)
    out = root / "out"
    first = _sdfbake("bake", str(root / "in"), "-o", str(out), "--config", str(cfg),
                     "--resolution", "64", "-j", "2", cwd=root, umask=0o022)
    assert first.returncode in (0, 1), first.stdout + first.stderr
    before = _rows(out)["ball"]
    assert before["validation"] and (out / "ball" / "turntable" / "render.json").exists()
    second = _sdfbake("bake", str(root / "in"), "-o", str(out), "--config", str(cfg),
                      "--resolution", "72", "--until", "tile", "-j", "2", cwd=root, umask=0o022)
    return out, before, second


@pytest.mark.slow
def test_rebake_with_a_new_config_removes_stale_downstream_outputs(rebaked):
    out, before, second = rebaked
    assert second.returncode == 0, second.stdout + second.stderr
    row = _rows(out)["ball"]
    assert row["resolution"] == "72" and before["resolution"] == "64"
    assert row["iou_min"] == "" and row["validation"] == "" and row["render_s"] == ""
    d = out / "ball"
    assert not (d / "turntable").exists() and not (d / "validation.json").exists()
    assert not (d / "validation").exists()
    rec = json.loads((d / "provenance" / "tile.json").read_text())
    sdf = json.loads((d / "provenance" / "sdf.json").read_text())
    assert rec["upstream"] == {"stage": "sdf", "key": sdf["key"]}
    assert sdf["config"]["resolution"] == 72


@pytest.mark.slow
def test_until_ends_with_stopped_after_and_exit_0(rebaked):
    out, _, second = rebaked
    assert second.returncode == 0
    assert _rows(out)["ball"]["status"] == "stopped after tile"
    assert "1 stopped after tile" in second.stdout


@pytest.mark.slow
def test_outputs_follow_the_umask(rebaked):
    out, _, _ = rebaked
    files = [p for p in out.rglob("*") if p.is_file() and ".snakemake" not in p.parts]
    assert files
    modes = {p.relative_to(out).as_posix(): oct(stat.S_IMODE(p.stat().st_mode)) for p in files}
    assert {m for m in modes.values()} == {"0o644"}, modes
    dirs = [p for p in out.rglob("*") if p.is_dir() and ".snakemake" not in p.parts]
    assert {oct(stat.S_IMODE(p.stat().st_mode)) for p in dirs} == {"0o755"}


def test_atomic_writes_take_the_umask(tmp_path):
    from sdfbake.pipeline.atomic import atomic_dir, write_bytes

    old = os.umask(0o027)
    try:
        write_bytes(tmp_path / "a.json", b"{}")
        with atomic_dir(tmp_path / "frames") as d:
            (d / "f.png").write_bytes(b"x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o640
    assert stat.S_IMODE((tmp_path / "frames").stat().st_mode) == 0o750


def test_atomic_dir_replaces_the_folder_whole(tmp_path):
    from sdfbake.pipeline.atomic import atomic_dir

    out = tmp_path / "turntable"
    out.mkdir()
    for i in range(5):
        (out / f"frame_{i:03d}.png").write_bytes(b"old")
    with atomic_dir(out) as d:
        (d / "frame_000.png").write_bytes(b"new")
    assert sorted(p.name for p in out.iterdir()) == ["frame_000.png"]
    with pytest.raises(RuntimeError), atomic_dir(out) as d:
        (d / "frame_000.png").write_bytes(b"half")
        raise RuntimeError("killed")
    assert (out / "frame_000.png").read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["turntable"]


@pytest.mark.slow
def test_render_into_a_turntable_folder_leaves_only_the_new_frames(rebaked, tmp_path):
    out, _, _ = rebaked
    grid = out / "ball" / "sdf.safetensors"
    dest = tmp_path / "tt"
    first = _sdfbake("render", str(grid), "-o", str(dest), "--frames", "4", "--size", "32",
                     cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    second = _sdfbake("render", str(grid), "-o", str(dest), "--frames", "2", "--size", "32",
                      cwd=tmp_path)
    assert second.returncode == 0, second.stderr
    frames = sorted(p.name for p in dest.glob("frame_*.png"))
    assert frames == ["frame_000.png", "frame_001.png"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    refused = _sdfbake("render", str(grid), "-o", str(other), "--frames", "2", "--size", "32",
                       cwd=tmp_path)
    assert refused.returncode == 2 and "notes.txt" in refused.stderr
    assert (other / "notes.txt").exists()


# ---- names --------------------------------------------------------------------------------------

def test_names_depend_on_the_set_of_paths_not_their_order(tmp_path):
    paths = [tmp_path / "a" / "cube.obj", tmp_path / "b" / "cube.obj", tmp_path / "a" / "cube.ply",
             tmp_path / "x" / "s" / "ball.obj", tmp_path / "y" / "s" / "ball.obj",
             tmp_path / "solo.obj"]
    names = unique_names(paths)
    assert unique_names(paths[::-1]) == names
    assert names[paths[1]] == "b_cube_obj" and names[paths[2]] == "a_cube_ply"
    assert names[paths[3]] == "x_s_ball" and names[paths[5]] == "solo"
    assert unique_names([tmp_path / "a" / "cube.obj", tmp_path / "b" / "cube.obj"]) == {
        tmp_path / "a" / "cube.obj": "a_cube", tmp_path / "b" / "cube.obj": "b_cube"}
    assert len(set(names.values())) == len(paths)


def test_names_keep_unicode_letters_in_nfc(tmp_path):
    nfd = unicodedata.normalize("NFD", "méš")
    files = [tmp_path / f"{nfd}.obj", tmp_path / "mäš.obj", tmp_path / "a b+c.obj",
             tmp_path / "logs.obj"]
    for f in files:
        f.write_text("x")
    by_folder = {s.path.name: s.name for s in resolve_inputs([str(tmp_path)])}
    by_files = {s.path.name: s.name for s in resolve_inputs([str(f) for f in files])}
    assert by_folder == by_files
    assert by_files[f"{nfd}.obj"] == "méš" == unicodedata.normalize("NFC", "méš")
    assert by_files["mäš.obj"] == "mäš" and by_files["a b+c.obj"] == "a_b_c"
    assert by_files["logs.obj"] == "mesh_logs"  # OUT/logs is the engine's


@pytest.mark.slow
def test_the_same_batch_in_two_orders_gives_the_same_folders(tmp_path):
    a = _ball(tmp_path / "a" / "cube.obj")
    b = _ball(tmp_path / "b" / "cube.obj", scale=0.8)
    u = _ball(tmp_path / "u" / unicodedata.normalize("NFD", "méš.obj"), scale=0.9)
    results = []
    for i, order in enumerate(([a, b, u], [u, b, a])):
        out = tmp_path / f"out{i}"
        proc = _sdfbake("bake", *map(str, order), "-o", str(out), "--resolution", "64",
                        "--until", "repair", "-j", "2", cwd=tmp_path)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        rows = _rows(out)
        results.append({n: r["source"] for n, r in rows.items()})
        assert {r["status"] for r in rows.values()} == {"stopped after repair"}
    assert results[0] == results[1] == {"a_cube": str(a), "b_cube": str(b), "méš": str(u)}
    assert (tmp_path / "out0" / "méš" / "repair.json").exists()


# ---- command-line checks --------------------------------------------------------------------------

@pytest.mark.parametrize("args, option", [
    (["bake", "x.obj", "--resolution", "0"], "--resolution"),
    (["bake", "x.obj", "--resolution", "5"], "--resolution"),
    (["bake", "x.obj", "--resolution", "100"], "--resolution"),
    (["bake", "x.obj", "-j", "-3"], "-j"),
    (["bake", "x.obj", "-j", "0"], "-j"),
    (["render", "g.safetensors", "--frames", "0"], "--frames"),
    (["render", "g.safetensors", "--frames", "-1"], "--frames"),
    (["render", "g.safetensors", "--size", "1"], "--size"),
    (["render", "g.safetensors", "--size", "0"], "--size"),
    (["render", "g.safetensors", "--elevation", "nan"], "--elevation"),
    (["render", "g.safetensors", "--threads", "-1"], "--threads"),
    (["validate", "d", "--threads", "0"], "--threads"),
])
def test_every_number_is_checked_naming_the_option(tmp_path, args, option):
    proc = _sdfbake(*args, cwd=tmp_path)
    assert proc.returncode == 2
    assert f"argument {option}" in proc.stderr, proc.stderr
    assert "defaults:" not in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "g").exists() and not (tmp_path / "turntable").exists()


@pytest.mark.parametrize("entry", ["nothing/*.obj", "empty_dir"])
def test_no_inputs_found_is_exit_2_naming_what_was_searched(tmp_path, entry):
    (tmp_path / "empty_dir").mkdir()
    proc = _sdfbake("bake", entry, "-o", str(tmp_path / "out"), cwd=tmp_path)
    assert proc.returncode == 2
    assert "no meshes found" in proc.stderr and entry.split("/")[0] in proc.stderr
    assert not (tmp_path / "out" / ".sdfbake-config.yaml").exists()


def test_output_that_is_a_file_is_a_clear_error(tmp_path):
    (tmp_path / "taken").write_text("x")
    proc = _sdfbake("bake", str(_ball(tmp_path / "b.obj")), "-o", str(tmp_path / "taken"),
                    cwd=tmp_path)
    assert proc.returncode == 2
    assert "exists and is not a folder" in proc.stderr and "Errno" not in proc.stderr


def test_a_refused_second_bake_leaves_the_first_ones_config_alone(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    config = out / ".sdfbake-config.yaml"
    config.write_text("the first bake's\n")
    with open(out / ".sdfbake.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        proc = _sdfbake("bake", str(_ball(tmp_path / "b.obj")), "-o", str(out), cwd=tmp_path)
    assert proc.returncode == 2 and "another sdfbake bake is running" in proc.stderr
    assert config.read_text() == "the first bake's\n"


def test_validate_on_a_folder_that_is_not_a_result_says_so(tmp_path):
    (tmp_path / "random").mkdir()
    proc = _sdfbake("validate", str(tmp_path / "random"), cwd=tmp_path)
    assert proc.returncode == 2
    assert "not a mesh folder of a bake" in proc.stderr and "earlier stages" not in proc.stderr


def test_render_of_a_missing_grid_creates_nothing(tmp_path):
    proc = _sdfbake("render", str(tmp_path / "gone.safetensors"), "--size", "64", cwd=tmp_path)
    assert proc.returncode == 2 and "no such grid file" in proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_version_and_help_with_defaults_and_exit_codes(tmp_path):
    import sdfbake
    from sdfbake.pipeline.cli import build_parser

    proc = _sdfbake("--version", cwd=tmp_path)
    assert proc.returncode == 0 and proc.stdout.startswith(f"sdfbake {sdfbake.__version__}")
    parser = build_parser()
    subs = next(a for a in parser._actions if a.dest == "command").choices
    for name, sub in [("sdfbake", parser), *subs.items()]:
        for action in sub._actions:
            if action.dest in ("help", "version", "command") or not action.option_strings:
                continue
            assert action.help and "default" in action.help, (name, action.option_strings)
    for text in (_sdfbake("--help", cwd=tmp_path).stdout,
                 _sdfbake("bake", "--help", cwd=tmp_path).stdout):
        assert "exit codes" in text and "130" in text and "stopped after STAGE" in text


# ---- the terminal: progress, logs, quiet, failures ------------------------------------------------

@pytest.fixture(scope="module")
def failing_batch(tmp_path_factory):
    root = tmp_path_factory.mktemp("term")
    good = _ball(root / "in" / "good.obj")
    manifest = root / "list.txt"
    manifest.write_text(f"{good}\n{root / 'in' / 'missing.obj'}\n")
    runs = {}
    for flag in ("", "-v", "-q"):
        out = root / f"out{flag}"
        args = ["bake", str(manifest), "-o", str(out), "--resolution", "64", "--until", "sdf",
                "-j", "2"]
        runs[flag] = (_sdfbake(*args, *([flag] if flag else []), cwd=root), out)
    return runs


@pytest.mark.slow
def test_no_engine_error_blocks_on_the_terminal_one_line_per_failed_mesh(failing_batch):
    proc, out = failing_batch[""]
    assert proc.returncode == 2
    for noise in ("CalledProcessError", "WorkflowError", "Error in rule", "Traceback", "shell:"):
        assert noise not in proc.stderr + proc.stdout
    failed = [ln for ln in proc.stdout.splitlines() if "missing" in ln and "FAILED" in ln]
    assert len(failed) == 1 and "not found" in failed[0].lower()
    assert "(log: out/missing/logs/repair.log)" in failed[0]  # relative to where the user stands
    assert "good: sdf done" in proc.stdout  # plain lines, not a terminal
    log = (out / "logs" / "snakemake.log").read_text()
    assert "rule repair" in log or "localrule" in log or "repair" in log
    assert len(proc.stdout.splitlines()) < 20


@pytest.mark.slow
def test_verbose_shows_the_engine_log_and_quiet_only_failures(failing_batch):
    verbose, _ = failing_batch["-v"]
    quiet, _ = failing_batch["-q"]
    assert "Finished job" in verbose.stderr or "steps (" in verbose.stderr
    assert "sdf done" not in quiet.stdout and "good" not in quiet.stdout
    assert "missing" in quiet.stdout and "2 meshes" in quiet.stdout


def test_the_live_view_draws_bars_running_meshes_and_failures(tmp_path):
    from sdfbake.pipeline.progress import BatchState, LineView, LiveView

    state = BatchState(["repair", "sdf"], ["a", "b", "c"], {"repair": {"a", "b"}, "sdf": {"a"}},
                       {"c": ("repair", "c.obj: repair: file not found")}, {"b": "sdf"})
    buf = io.StringIO()
    view = LiveView(tmp_path, stream=buf)
    view.console.force_terminal = True
    view.start(BatchState(["repair", "sdf"], ["a", "b", "c"], {"repair": set(), "sdf": set()}))
    view.update(state)
    panel = view._panel(state)
    view.stop()
    from rich.console import Console

    c = Console(file=io.StringIO(), width=120, record=True)
    c.print(panel)
    drawn = c.export_text()
    assert "repair" in drawn and "2/3" in drawn and "1/3" in drawn
    assert "running: b (sdf" in drawn and "ETA" in drawn and "failed 1" in drawn
    assert "c: FAILED in repair" in buf.getvalue()
    lines = io.StringIO()
    plain = LineView(tmp_path, stream=lines)
    plain.start(BatchState(["repair", "sdf"], ["a", "b", "c"], {"repair": set(), "sdf": set()}))
    plain.update(state)
    out = lines.getvalue()
    assert "a: repair done (2/3)" in out and "c: FAILED in repair" in out
    assert "\x1b[" not in out


def test_a_chain_job_shows_its_next_stage_as_running(tmp_path):
    """A chain process (and its forked stages, which carry its command line) is shown running
    the mesh's first stage not done; a stage process its own stage."""
    from sdfbake.pipeline.freshness import record_path
    from sdfbake.pipeline.progress import scan

    class Proc:
        def __init__(self, *argv):
            self.argv = ["python", "-m", "sdfbake.pipeline.stages", *argv]

        def cmdline(self):
            return self.argv

    for name, done in (("a", ["repair", "sdf"]), ("b", [])):
        for stage in done:
            record_path(tmp_path / name, stage).parent.mkdir(parents=True, exist_ok=True)
            record_path(tmp_path / name, stage).write_text("{}")
    procs = [Proc("chain", "--src", "a.obj", "--out-dir", str(tmp_path / "a")),
             Proc("chain", "--src", "a.obj", "--out-dir", str(tmp_path / "a")),
             Proc("repair", "--src", "b.obj", "--out-dir", str(tmp_path / "b"))]
    state = scan(tmp_path, ["a", "b"], "validate", 0.0, procs)
    assert state.running == {"a": "tile", "b": "repair"}


@pytest.mark.slow
def test_info_on_the_vdb_shows_the_baked_domain_and_band(rebaked, tmp_path):
    out, _, _ = rebaked
    d = out / "ball"
    texts = [_sdfbake("info", str(d / f), cwd=tmp_path).stdout for f in ("sdf.safetensors", "sdf.vdb")]

    def lines(text: str) -> list[str]:
        return [ln.split("(")[0] if ln.startswith("bricks") else ln for ln in text.splitlines()
                if ln.startswith(("resolution", "world bounds", "voxel size"))] + \
            [ln.split(", band")[1] for ln in text.splitlines() if ", band" in ln]

    assert lines(texts[0]) == lines(texts[1]) and "72³" in texts[1] and "±3 voxels" in texts[1]


_BLAS_THREADS = """
import os, sys
entry = sys.argv[1]
if entry != "none":
    from sdfbake.pipeline import cli, stages
    try:
        (cli if entry == "cli" else stages).main(["--help"])
    except SystemExit:
        pass
import numpy as np
a = np.random.default_rng(0).random((600, 600))
a @ a  # a product OpenBLAS threads when it has workers
print(len(os.listdir("/proc/self/task")), os.environ.get("OPENBLAS_NUM_THREADS"))
"""


def _threads_after_blas(entry: str, env: dict) -> tuple[int, str]:
    out = subprocess.run([sys.executable, "-c", _BLAS_THREADS, entry], capture_output=True, text=True,
                         env=env, check=True).stdout.splitlines()[-1].split()  # after --help's usage
    return int(out[0]), out[1]


def test_entry_points_keep_openblas_to_one_thread():
    """``sdfbake`` and ``python -m sdfbake.pipeline.stages`` set OPENBLAS_NUM_THREADS=1 before
    numpy loads: a process they start has no OpenBLAS workers (they spin beside the tracer
    after each threaded product). A value the user set is kept."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    control, _ = _threads_after_blas("none", env)
    if control == 1:
        pytest.skip("OpenBLAS starts no worker threads on this machine (one core)")
    assert _threads_after_blas("cli", env) == (1, "1")
    assert _threads_after_blas("stages", env) == (1, "1")
    assert _threads_after_blas("cli", {**env, "OPENBLAS_NUM_THREADS": "2"}) == (2, "2")
