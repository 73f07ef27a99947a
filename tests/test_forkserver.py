"""The fork server of local chain jobs: the same bake, signals passed on, a dead job's chain
stopped, a job without a reachable server running its chain itself."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from meshes import box_mesh, write_obj

from sdfbake.pipeline import forkserver

UNTIL_TILE = "stop_after: tile\nsdf: {resolution: 48}\n"


def _chain(src: Path, d: Path, config: Path, env: dict, **kw) -> subprocess.Popen:
    d.mkdir(parents=True, exist_ok=True)
    log = open(d.parent / f"{d.name}.chain.log", "wb")
    cmd = [sys.executable, "-m", "sdfbake.pipeline.stages", "chain", "--src", str(src),
           "--out-dir", str(d), "--config", str(config), "--threads", "1"]
    return subprocess.Popen(cmd, env={**os.environ, **env}, stdout=log, stderr=log, **kw)


def _log(d: Path) -> str:
    return (d.parent / f"{d.name}.chain.log").read_text()


def _wait_for(what, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not what():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def _alive(procs: list[psutil.Process]) -> list[int]:
    out = []
    for p in procs:
        try:
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                out.append(p.pid)
        except psutil.Error:
            pass
    return out


@pytest.fixture
def inputs(tmp_path):
    mesh = write_obj(tmp_path / "box.obj", *box_mesh())
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nf 1 2 3\n")
    config = tmp_path / "config.yaml"
    config.write_text(UNTIL_TILE)
    return mesh, bad, config


def test_a_chain_in_the_fork_server_bakes_what_the_job_bakes_alone(tmp_path, inputs):
    mesh, bad, config = inputs
    with forkserver.start(["repair", "sdf", "tile"], tmp_path / "server.log") as server:
        served = _chain(mesh, tmp_path / "served" / "box", config, server.env)
        failed = _chain(bad, tmp_path / "served" / "bad", config, server.env)
        assert served.wait(120) == 0, _log(tmp_path / "served" / "box")
        assert failed.wait(120) == 1
    alone = _chain(mesh, tmp_path / "alone" / "box", config, {})
    assert alone.wait(120) == 0, _log(tmp_path / "alone" / "box")
    assert "chain run by the fork server" in _log(tmp_path / "served" / "box")
    assert "fork server" not in _log(tmp_path / "alone" / "box")
    sha = [json.loads((tmp_path / k / "box" / "bake.json").read_text())["grid_sha256"]
           for k in ("served", "alone")]
    assert sha[0] == sha[1]
    for k in ("served", "alone"):
        logs = tmp_path / k / "box" / "logs"
        assert all((logs / f"{s}.log").stat().st_size > 0 for s in ("repair", "sdf", "tile"))
    err = json.loads((tmp_path / "served" / "bad" / "error.json").read_text())
    assert err["stage"] == "repair" and "bad.obj" in err["message"]
    # the server is gone with its socket's folder; it logged each chain it forked
    assert server.proc.poll() is not None and not Path(server.folder).exists()
    text = (tmp_path / "server.log").read_text()
    assert "fork server ready" in text and text.count("chain of") == 2


# A server whose repair stage hangs, so a job can be stopped while its stage runs.
HANGING_SERVER = """
import sys, time
from sdfbake.pipeline import forkserver, stages

def hang(src, d, section, threads):
    print("stage running", flush=True)
    time.sleep(120)

stages.STAGES["repair"] = (hang, "repair", stages.STAGES["repair"][2])
forkserver.serve(int(sys.argv[1]), [])
"""


@pytest.fixture
def hanging_server(tmp_path):
    path = str(tmp_path / "s.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(8)
    proc = subprocess.Popen([sys.executable, "-c", HANGING_SERVER, str(listener.fileno())],
                            pass_fds=[listener.fileno()], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    listener.close()
    yield proc, {forkserver.ENV: path}
    proc.kill()
    proc.wait()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_stopped_or_killed_job_stops_its_chain_and_stage(tmp_path, inputs, hanging_server, sig):
    """SIGTERM to the job is passed on (the job exits 128 + 15 like a chain of its own); a job
    killed outright closes its connection and its chain stops. Either way the stage's session
    is stopped and nothing is recorded as failed."""
    mesh, _, config = inputs
    server, env = hanging_server
    d = tmp_path / "m" / "box"
    job = _chain(mesh, d, config, env)
    stage_log = d / "logs" / "repair.log"
    _wait_for(lambda: stage_log.exists() and "stage running" in stage_log.read_text())
    tree = psutil.Process(server.pid).children(recursive=True)  # the chain and its stage
    assert len(tree) == 2
    job.send_signal(sig)
    rc = job.wait(30)
    assert rc == (128 + signal.SIGTERM if sig == signal.SIGTERM else -signal.SIGKILL)
    _wait_for(lambda: not _alive(tree), timeout=15)
    assert not (d / "error.json").exists()
    assert server.poll() is None  # the server serves on


def test_a_job_without_a_reachable_server_runs_its_chain_itself(tmp_path, inputs):
    mesh, _, config = inputs
    d = tmp_path / "m" / "box"
    job = _chain(mesh, d, config, {forkserver.ENV: str(tmp_path / "no-server.sock")})
    assert job.wait(120) == 0, _log(d)
    assert "cannot be reached" in _log(d) and "running the chain in this process" in _log(d)
    assert (d / "bake.json").exists()


@pytest.mark.parametrize("payload", [
    json.dumps({"argv": ["chain"], "cwd": "/", "env": {}, "umask": 0o22, "streams": [0, 1, 2]}).encode(),
    json.dumps({"argv": ["chain"]}).encode(),  # no streams named
    json.dumps([1, 2]).encode(),
    b"not json",
])
def test_the_server_drops_a_bad_request_and_serves_on(tmp_path, hanging_server, payload):
    """A request without the streams it names, or that is not a request, is dropped (a job
    then runs its chain itself), and the server serves on."""
    server, env = hanging_server
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    conn.connect(env[forkserver.ENV])
    conn.sendall(forkserver._LENGTH.pack(len(payload)) + payload)
    conn.settimeout(15)
    assert conn.recv(16) == b""  # dropped, nothing forked
    time.sleep(0.2)
    assert server.poll() is None and psutil.Process(server.pid).children() == []
