"""A warm process that runs a local bake's chain jobs: the interpreter and the stages' imports
are paid once a bake instead of once a mesh.

``sdfbake bake`` with local chain jobs (:func:`start`) opens a Unix socket in a private folder,
starts ``python -m sdfbake.pipeline.stages serve`` on it (:func:`serve`: it imports what the
batch's stages need, then waits) and names the socket in ``SDFBAKE_FORKSERVER`` for the
engine's jobs. A chain job (``python -m sdfbake.pipeline.stages chain ...``) that finds the
variable hands its arguments, working folder, environment, umask and standard streams to the
server (:func:`run_remote`); the server forks a child that runs the chain as the job would have
run it (its stages are supervised forks of that child), and the job exits with the child's
status.

- Signals the job receives (SIGINT, SIGTERM, SIGHUP) are passed on to the child. A job that
  dies without one (SIGKILL) closes its connection, and the child stops as on SIGTERM.
- Without the variable, or when the server cannot be reached, the job runs the chain itself.
- Only this user can connect: the socket's folder is private (0700) and the server checks the
  peer's uid.

The job's side imports nothing heavy: it costs a bare interpreter's start (~0.05 s).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import struct
import sys
from pathlib import Path
from typing import Any

log = logging.getLogger("sdfbake.forkserver")

ENV = "SDFBAKE_FORKSERVER"
_LENGTH = struct.Struct("<Q")  # the request's byte count, before its JSON
_REPLY = struct.Struct("<ci")  # b"P" + the child's pid once it runs; b"R" + its exit status
_STREAMS = (0, 1, 2)
# how long the server waits for a connected job's request before dropping it
REQUEST_TIMEOUT_S = 10.0


# ---- the bake's side ----------------------------------------------------------------------------

class Server:
    """A running fork server (:func:`start`): ``env`` names it for the engine's jobs."""

    def __init__(self, proc: Any, folder: str, path: str):
        self.proc, self.folder, self.path = proc, folder, path
        self.env = {ENV: path}

    def stop(self, grace_s: float = 5.0) -> None:
        """End the server (the chains it started are processes of their own) and remove its
        socket's folder."""
        import shutil
        import subprocess

        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self.folder, ignore_errors=True)

    def __enter__(self) -> Server:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start(stages: list[str], log_file: Path) -> Server:
    """Start a fork server that pre-imports what ``stages`` need; its output goes to
    ``log_file``. The socket listens before this returns, so a job never finds it missing."""
    import subprocess
    import tempfile

    from sdfbake.pipeline.processes import die_with_parent

    folder = tempfile.mkdtemp(prefix="sdfbake-")  # 0700: this user's only
    path = os.path.join(folder, "chain.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        listener.bind(path)
        listener.listen(128)
        log_file.parent.mkdir(parents=True, exist_ok=True)
        with open(log_file, "ab") as out:
            proc = subprocess.Popen(
                [sys.executable, "-m", "sdfbake.pipeline.stages", "serve",
                 "--fd", str(listener.fileno()), "--stages", ",".join(stages)],
                pass_fds=[listener.fileno()], stdin=subprocess.DEVNULL, stdout=out, stderr=out,
                preexec_fn=die_with_parent)
    except BaseException:
        import shutil

        shutil.rmtree(folder, ignore_errors=True)
        raise
    finally:
        listener.close()  # the server holds its own copy
    return Server(proc, folder, path)


# ---- the server ---------------------------------------------------------------------------------

def serve(listener_fd: int, stages: list[str]) -> int:
    """Import what ``stages`` need, then fork a chain for each job that connects to the
    listening socket ``listener_fd``, until SIGTERM (or the bake's death: SIGKILL)."""
    import select

    from sdfbake.pipeline.processes import die_with_parent, reap_orphans
    from sdfbake.pipeline.stages import warm_up

    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C: the bake stops us
    listener = socket.socket(fileno=listener_fd)
    warm_up(stages)
    log.info("fork server ready (pid %d): %s", os.getpid(), ", ".join(stages))
    uid = os.getuid()
    while True:
        ready, _, _ = select.select([listener], [], [], 1.0)
        reap_orphans()  # the chains that ended
        if not ready:
            continue
        try:
            conn, _ = listener.accept()
        except OSError:
            continue
        try:
            conn.settimeout(REQUEST_TIMEOUT_S)
            pid, peer_uid, _ = struct.unpack("3i", conn.getsockopt(
                socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))
            if peer_uid != uid:
                raise PermissionError(f"a connection from uid {peer_uid} (pid {pid}) refused")
            request, fds = _receive(conn)
            conn.settimeout(None)
        except (OSError, ValueError, KeyError, TypeError) as exc:  # nothing forked
            log.warning("fork server: a job's request dropped: %r", exc)
            conn.close()
            continue
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        child = os.fork()
        if child == 0:
            listener.close()
            _run_job(conn, fds, request)  # never returns
        conn.close()
        for fd in fds:
            os.close(fd)
        log.info("fork server: chain of %s in pid %d", request.get("argv"), child)


def _receive(conn: socket.socket) -> tuple[dict, list[int]]:
    """The request (JSON after its length) and the streams sent with its first bytes."""
    data, fds, _, _ = socket.recv_fds(conn, 1 << 16, len(_STREAMS))
    try:
        while len(data) < _LENGTH.size:
            data += _recv_some(conn)
        (n,) = _LENGTH.unpack_from(data)
        while len(data) < _LENGTH.size + n:
            data += _recv_some(conn)
        request = json.loads(data[_LENGTH.size:_LENGTH.size + n])
        if len(fds) != len(request["streams"]):
            raise ValueError("the request's streams did not arrive")
    except BaseException:
        for fd in fds:
            os.close(fd)
        raise
    return request, fds


def _recv_some(conn: socket.socket) -> bytes:
    part = conn.recv(1 << 16)
    if not part:
        raise ValueError("the job closed its connection mid-request")
    return part


def _run_job(conn: socket.socket, fds: list[int], request: dict) -> None:
    """The forked child: become the job (streams, folder, environment, umask, signals), run
    its chain, send its exit status, exit."""
    import threading
    import traceback

    from sdfbake.pipeline.processes import exit_forked

    rc = 1
    try:
        for fd, stream in zip(fds, request["streams"], strict=True):
            os.dup2(fd, stream)
            os.close(fd)
        for stream in set(_STREAMS) - set(request["streams"]):
            null = os.open(os.devnull, os.O_RDWR)
            os.dup2(null, stream)
            os.close(null)
        os.umask(request["umask"])
        os.chdir(request["cwd"])
        os.environ.clear()
        os.environ.update(request["env"])
        os.environ.pop(ENV, None)  # the chain runs here, not in another fork
        signal.signal(signal.SIGINT, signal.default_int_handler)
        for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGCHLD):
            signal.signal(sig, signal.SIG_DFL)
        logging.root.handlers.clear()  # the job configures its own, as a fresh process would
        conn.sendall(_REPLY.pack(b"P", os.getpid()))
        threading.Thread(target=_stop_when_closed, args=(conn,), daemon=True).start()
        from sdfbake.pipeline.stages import main

        rc = main(request["argv"])
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else 1
    except BaseException:
        traceback.print_exc()
    finally:
        exit_forked(rc, lambda: conn.sendall(_REPLY.pack(b"R", rc)))


def _stop_when_closed(conn: socket.socket) -> None:
    """The job sends nothing after its request: readable means it is gone, so stop as on
    SIGTERM (the supervised stage's session is stopped and swept)."""
    import select

    select.select([conn], [], [])
    os.kill(os.getpid(), signal.SIGTERM)


# ---- the job's side -----------------------------------------------------------------------------

def run_remote(argv: list[str]) -> int | None:
    """Run ``python -m sdfbake.pipeline.stages ARGV`` in a fork of the server named by
    ``SDFBAKE_FORKSERVER`` and return its exit status; None (run it here) without a server or
    when it cannot be reached."""
    path = os.environ.get(ENV)
    if not path:
        return None
    streams = [fd for fd in _STREAMS if _is_open(fd)]
    umask = os.umask(0)
    os.umask(umask)
    payload = json.dumps({"argv": argv, "cwd": os.getcwd(), "env": dict(os.environ),
                          "umask": umask, "streams": streams}).encode()
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        conn.connect(path)
        socket.send_fds(conn, [_LENGTH.pack(len(payload)) + payload], streams)
        started = _reply(conn)
        if started is None or started[0] != b"P":
            raise ConnectionError("the server ended the connection")
    except OSError as exc:
        conn.close()
        print(f"sdfbake: the fork server {path} cannot be reached ({exc}); "
              "running the chain in this process", file=sys.stderr, flush=True)
        return None
    pid = started[1]
    print(f"sdfbake: chain run by the fork server, pid {pid}", file=sys.stderr, flush=True)
    forwarded: list[int] = []

    def forward(signum: int, frame: Any) -> None:
        forwarded.append(signum)
        try:
            os.kill(pid, signum)
        except ProcessLookupError:
            pass

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, forward)
    try:
        ended = _reply(conn)
    except OSError:
        ended = None
    if ended is not None and ended[0] == b"R":
        return ended[1]
    if forwarded:
        return 128 + forwarded[0]
    print(f"sdfbake: the chain's process {pid} ended without an exit status", file=sys.stderr,
          flush=True)
    return 1


def _reply(conn: socket.socket) -> tuple[bytes, int] | None:
    data = b""
    while len(data) < _REPLY.size:
        part = conn.recv(_REPLY.size - len(data))
        if not part:
            return None
        data += part
    return _REPLY.unpack(data)


def _is_open(fd: int) -> bool:
    try:
        os.fstat(fd)
    except OSError:
        return False
    return True
