"""One ``sdfbake bake`` run around the workflow engine: its log, the progress view, interrupts.

The engine (Snakemake) writes only to ``<out>/logs/snakemake.log`` (and to the terminal with
``-v``); what the user sees comes from :mod:`sdfbake.pipeline.progress`. On SIGINT, SIGTERM or
SIGHUP the engine is killed at once (it starts no new job), every stage supervisor is asked to
stop its stage (SIGTERM; it stops the stage's session and sweeps what it was writing), and
whatever is still alive after ``STOP_GRACE_S`` is killed — the CLI is a child subreaper
(:mod:`sdfbake.pipeline.processes`), so it finds every process of the bake. A second signal
skips the grace. Then temporaries are swept, stale outputs pruned, and the summary of what
finished is written; the engine's ``--rerun-incomplete`` makes the same command resume.

With local chain jobs the bake first starts a fork server (:mod:`sdfbake.pipeline.forkserver`)
that imports what the stages need; the jobs run their chains in forks of it. Its process and
its chains carry the ``sdfbake.pipeline.stages`` command line too, so a stop reaches them.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sdfbake.pipeline import processes
from sdfbake.pipeline.progress import LineView, LiveView, scan
from sdfbake.pipeline.stages import sweep_temporaries

log = logging.getLogger("sdfbake.bake")

STOP_GRACE_S = 3.0
POLL_S = 0.5


@dataclass
class BakeResult:
    """How a run ended: ``interrupted`` names the signal, ``engine_error`` a workflow failure
    that is not a mesh's own (the DAG could not be built, the engine crashed)."""

    returncode: int
    seconds: float
    log_path: Path
    interrupted: str | None = None
    engine_error: str | None = None


def _is_supervisor(p: Any) -> bool:
    """A ``sdfbake.pipeline.stages`` process that is not the stage itself (that one leads its
    own session): the supervisor of a stage, or a shard job."""
    try:
        return "sdfbake.pipeline.stages" in p.cmdline() and os.getsid(p.pid) != p.pid
    except Exception:
        return False


def _pump(stream: Any, log_file: Any, echo: bool) -> None:
    for line in iter(stream.readline, b""):
        log_file.write(line)
        log_file.flush()
        if echo:
            sys.stderr.buffer.write(line)
            sys.stderr.flush()


def _sweep(out: Path, names: list[str]) -> None:
    """Temporaries of killed writes: in every mesh folder, and the summary's and report's."""
    for name in names:
        sweep_temporaries(out / name)
    for pattern in (".summary.csv.*", ".report.html.*", "..sdfbake-config.yaml.*",
                    ".snakemake/tmp.*"):
        for p in out.glob(pattern):
            if p.is_dir():
                import shutil

                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)


def run_bake(cmd: list[str], out: Path, sources: dict[str, Path], config: dict[str, Any],
             verbose: bool = False, quiet: bool = False, live: bool = False,
             forkserver: bool = False) -> BakeResult:
    """Run the engine command ``cmd`` on the batch in ``out`` and write its summary.

    Parameters
    ----------
    cmd : list of str
        The Snakemake command line (:func:`sdfbake.pipeline.workflow.snakemake_command`).
    out : Path
        The output folder (already locked by the caller).
    sources : dict
        Mesh name → source file, as the workflow resolves them.
    config : dict
        The batch config with defaults filled in (what the stages receive).
    verbose, quiet, live : bool
        Echo the engine's log to stderr; print only failures; use the ``rich`` live view.
    forkserver : bool
        Run the chain jobs in forks of one warm server (:mod:`sdfbake.pipeline.forkserver`,
        its log ``<out>/logs/forkserver.log``), started before the engine.

    Returns
    -------
    BakeResult
    """
    from sdfbake.pipeline.freshness import batch_stages, prune_stale
    from sdfbake.pipeline.workflow import SUMMARY_BY_CALLER, finish_batch

    signals: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: signals.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    t0, since = time.monotonic(), time.time()
    names = sorted(sources)
    stop_after = config.get("stop_after", "validate")
    stages = batch_stages(config)
    log_path = out / "logs" / "snakemake.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    processes.become_subreaper()
    view = (LiveView if live else LineView)(out, quiet=quiet)
    rc = 0
    server = None
    try:
        for name, src in sources.items():  # nothing stale is taken for done
            prune_stale(out / name, config, src, stop_after)
        with open(log_path, "wb") as log_file:
            log_file.write(("$ " + " ".join(cmd) + "\n").encode())
            log_file.flush()
            view.start(scan(out, names, stop_after, since, stages=stages))
            engine = None
            if forkserver and not signals:
                from sdfbake.pipeline import forkserver as fs

                server = fs.start(stages, out / "logs" / "forkserver.log")
            if not signals:
                engine = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                          stdin=subprocess.DEVNULL,
                                          env={**os.environ, SUMMARY_BY_CALLER: "1",
                                               **(server.env if server else {})})
                pump = threading.Thread(target=_pump, args=(engine.stdout, log_file, verbose),
                                        daemon=True)
                pump.start()
            while engine is not None and engine.poll() is None and not signals:
                view.update(scan(out, names, stop_after, since, processes.descendants(), stages))
                deadline = time.monotonic() + POLL_S
                while time.monotonic() < deadline and engine.poll() is None and not signals:
                    time.sleep(0.05)
            if signals:
                _stop(engine, signals)
            if engine is not None:
                rc = engine.wait()
                pump.join(5)
        _sweep(out, names)
        finish_batch(out, sources, config, interrupted=bool(signals))
        state = scan(out, names, stop_after, since, stages=stages)
        view.update(state)
    finally:
        if server is not None:
            server.stop()
        view.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    result = BakeResult(rc, time.monotonic() - t0, log_path)
    if signals:
        result.interrupted = signal.Signals(signals[0]).name
    elif rc != 0 and not state.failed:
        result.engine_error = (f"the workflow engine stopped (exit {rc}) before the meshes "
                               f"finished; see {log_path}")
    return result


def _stop(engine: subprocess.Popen | None, signals: list[int]) -> None:
    """Stop every process of the bake (see the module docstring)."""
    log.info("stopping the bake (%s)", signal.Signals(signals[0]).name)
    if engine is not None:
        try:
            engine.kill()  # first: it must start no new job
        except ProcessLookupError:
            pass
    supervisors = [p for p in processes.descendants() if _is_supervisor(p)]
    processes.stop_tree(supervisors, STOP_GRACE_S, hurry=lambda: len(signals) > 1)
