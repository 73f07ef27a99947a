"""Every process a bake started, found and stopped: the CLI's side of Ctrl-C and SIGTERM.

The stage supervisors put each stage in its own session (so a memory or time limit stops the
stage with its workers), which also hides those sessions from a terminal's Ctrl-C and from a
signal to the CLI's process group. The CLI therefore makes itself a *child subreaper*
(Linux ``PR_SET_CHILD_SUBREAPER``): a process of the bake whose parent died is re-parented to
the CLI instead of to init, so :func:`descendants` still sees the whole tree, whatever died
first.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import time
from collections.abc import Callable
from typing import NoReturn

import psutil

log = logging.getLogger("sdfbake.processes")

PR_SET_CHILD_SUBREAPER = 36


def become_subreaper() -> bool:
    """Adopt the orphaned descendants of this process (Linux only); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


PR_SET_PDEATHSIG = 1


def single_threaded_blas() -> None:
    """One OpenBLAS thread in this process and in every process it starts, unless the user set
    ``OPENBLAS_NUM_THREADS``. A bake's parallelism is its own (TBB, thread pools, a job a
    core) and its numpy products are small (n × 3 by 3 × 3), while OpenBLAS's idle workers (a
    pool in numpy's copy and another in scipy's) spin for about 0.1 s after each threaded call,
    on the cores the tracer and the distance kernel use. Takes effect only before numpy is
    first imported: the entry points (``sdfbake``, ``python -m sdfbake.pipeline.stages``) call
    it first."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def die_with_parent() -> None:
    """``preexec_fn`` of a stage process: SIGKILL it when its supervisor dies, even by SIGKILL
    (Linux only; elsewhere nothing happens)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def descendants() -> list[psutil.Process]:
    """Every live process below this one (children, grandchildren, adopted orphans)."""
    try:
        return [p for p in psutil.Process().children(recursive=True) if p.is_running()
                and p.status() != psutil.STATUS_ZOMBIE]
    except psutil.Error:
        return []


def reap_orphans() -> None:
    """Collect the exit status of every child that has ended (adopted orphans too), so none
    stays a zombie."""
    while True:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return


def exit_forked(rc: int, last: Callable[[], None] | None = None) -> NoReturn:
    """End a forked child: flush Python's stdout and stderr, call ``last`` (a failure of either
    ignored), then ``os._exit(rc)`` — never back into the frames it shares with its parent."""
    import sys

    try:
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        if last is not None:
            last()
    except BaseException:
        pass
    finally:
        os._exit(rc)


def signal_all(sig: int, processes: list[psutil.Process]) -> None:
    for p in processes:
        with contextlib.suppress(psutil.Error):
            p.send_signal(sig)


def stop_tree(first: list[psutil.Process], grace_s: float, hard: bool = False,
              hurry: Callable[[], bool] = lambda: False) -> list[int]:
    """Stop ``first`` (the processes to ask politely), then everything left below this process.

    ``first`` gets SIGTERM (SIGKILL when ``hard``); after ``grace_s`` every remaining
    descendant gets SIGKILL, repeatedly, until none is left; exit statuses are collected on the
    way (a ``Popen`` among them then reads 0). ``hurry()`` turning true ends the grace early
    (a second Ctrl-C). Returns the pids still alive (empty on success).
    """
    signal_all(signal.SIGKILL if hard else signal.SIGTERM, first)
    deadline = time.monotonic() + (0 if hard else grace_s)
    while time.monotonic() < deadline and descendants() and not hurry():
        time.sleep(0.05)
        reap_orphans()
    for _ in range(100):
        left = descendants()
        if not left:
            break
        signal_all(signal.SIGKILL, left)
        time.sleep(0.05)
        reap_orphans()
    reap_orphans()
    left = descendants()
    if left:
        log.warning("processes still running after the stop: %s", [p.pid for p in left])
    return [p.pid for p in left]

