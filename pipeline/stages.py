"""File adapters of the stages, run one per Snakemake job: ``python -m sdfbake.pipeline.stages``.

Each adapter only moves files and arguments: read inputs, call the pure core, write outputs
atomically. A stage that fails writes ``<mesh dir>/error.json`` (stage, problem, message) and
exits 1, so Snakemake (``--keep-going``) marks that mesh failed and goes on with the others;
the batch summary reads the file. Nothing partial is ever left behind.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sdfbake.pipeline.atomic import atomic_dir, write_json
from sdfbake.pipeline.errors import BakeError
from sdfbake.pipeline.workflow import STAGE_MARKERS

log = logging.getLogger("sdfbake.stages")

ERROR_FILE = "error.json"


def record_failure(mesh_dir: Path, stage: str, source: str, problem: str, hint: str = "",
                   message: str | None = None) -> int:
    """Log the failure and write ``<mesh_dir>/error.json`` (what the summary reads); returns 1."""
    message = message or f"{source}: {stage}: {problem}"
    log.error("%s", message)
    write_json(mesh_dir / ERROR_FILE, {"stage": stage, "source": source, "problem": problem,
                                       "message": message, "hint": hint})
    return 1


def run_guarded(stage: str, mesh_dir: Path, source: str, body: Callable[[], None],
                section: dict | None = None) -> int:
    """Run ``body``; on failure record ``error.json`` in ``mesh_dir`` and return 1.

    On success the stage's provenance record (config ``section`` and the upstream it read,
    see :mod:`sdfbake.pipeline.freshness`) is written after its outputs.
    """
    from sdfbake.pipeline import freshness

    mesh_dir.mkdir(parents=True, exist_ok=True)
    sweep_temporaries(mesh_dir)  # a previous run may have been killed mid-write
    stale = mesh_dir / ERROR_FILE
    if stale.exists():
        stale.unlink()
    upstream = freshness.begin(mesh_dir, stage, source)
    t0 = time.perf_counter()
    try:
        body()
        freshness.finish(mesh_dir, stage, section or {}, upstream)
    except BakeError as exc:
        return record_failure(mesh_dir, stage, source, exc.problem, exc.hint, str(exc))
    except MemoryError:
        return record_failure(mesh_dir, stage, source, "out of memory", "lower sdf.resolution")
    except Exception as exc:  # an internal error: keep the traceback in the log, not the summary
        log.error("internal error in stage %s:\n%s", stage, traceback.format_exc())
        return record_failure(mesh_dir, stage, source, "internal error", "see the stage log",
                              f"{source}: {stage}: internal error: {type(exc).__name__}: {exc}")
    log.info("%s done in %.2f s", stage, time.perf_counter() - t0)
    return 0


def sweep_temporaries(mesh_dir: Path) -> None:
    """Remove what a killed atomic write left behind: ``.<name>.<random>`` files and
    ``.<name>.<random>.tmp|.old`` folders (see atomic.py)."""
    import shutil

    if not mesh_dir.is_dir():
        return
    for f in list(mesh_dir.rglob(".*")):
        if f.name.count(".") < 2:
            continue
        if f.is_dir() and f.suffix in (".tmp", ".old"):
            shutil.rmtree(f, ignore_errors=True)
        elif f.is_file():
            f.unlink(missing_ok=True)


# how long a stopped stage's process session has to exit on SIGTERM before it is killed
STOP_GRACE_S = 1.5


def run_supervised(stage: str, src: str, d: Path, section: dict, threads: int,
                   timeout_s: float, mem_mb: float, log_file: Path | None = None,
                   warm: bool = False) -> int:
    """Run one stage in a child process that is killed past ``timeout_s`` or ``mem_mb``.

    The child (with its worker processes) runs in its own session so the whole tree is
    stopped; the stop is recorded in ``error.json`` like any other failure. When this process
    receives SIGINT, SIGTERM or SIGHUP, the child's session gets SIGTERM (SIGKILL after
    ``STOP_GRACE_S``), what it was writing is swept, nothing is recorded, and 128 + the signal
    number is returned: an interrupted stage is unfinished, not failed.

    ``warm``: the child is a fork of this process (:func:`_fork_stage`), so what this process
    has imported (:func:`warm_up`) is not imported again; otherwise a fresh interpreter.
    """
    import os
    import signal
    import subprocess
    import threading

    import psutil

    cmd = [sys.executable, "-m", "sdfbake.pipeline.stages", stage, "--src", src,
           "--out-dir", str(d), "--cfg", json.dumps(section), "--threads", str(threads)]
    stop: list[int] = []
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            previous[sig] = signal.signal(sig, lambda signum, frame: stop.append(signum))
    out = open(log_file, "ab") if log_file else None
    t0 = time.monotonic()
    child = exit_fd = None
    try:
        from sdfbake.pipeline.processes import die_with_parent

        if warm:
            child = _fork_stage(stage, src, d, section, threads, out)
        else:
            child = subprocess.Popen(cmd, start_new_session=True, stdout=out, stderr=out,
                                     preexec_fn=die_with_parent)
        exit_fd = _pidfd(child.pid)
        problem = None
        while child.poll() is None:
            if stop:
                _stop_session(child, STOP_GRACE_S)
                sweep_temporaries(d)
                log.warning("%s: stage %s stopped by %s", d.name, stage,
                            signal.Signals(stop[0]).name)
                return 128 + stop[0]
            _wait_exit(exit_fd, LIMIT_POLL_S)
            try:
                tree = [psutil.Process(child.pid), *psutil.Process(child.pid).children(recursive=True)]
                rss = sum(p.memory_info().rss for p in tree) / 2**20
            except psutil.Error:
                continue
            if time.monotonic() - t0 > timeout_s:
                problem = f"exceeded the wall-clock limit of {timeout_s:g} s"
            elif mem_mb and rss > mem_mb:
                problem = f"exceeded the memory limit of {mem_mb:g} MB (resident {rss:.0f} MB)"
            if problem:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait()
                sweep_temporaries(d)
                return record_failure(d, stage, src, problem, "raise limits.* or lower sdf.resolution")
        if stop:  # the child ended while the stop was on its way
            sweep_temporaries(d)
            return 128 + stop[0]
        if child.returncode < 0 and not (d / ERROR_FILE).exists():  # died by a signal
            sweep_temporaries(d)
            name = signal.Signals(-child.returncode).name
            return record_failure(d, stage, src, f"crashed ({name})", "see the stage log")
        return child.returncode
    finally:
        if child is not None and child.poll() is None:  # an exception on the way out
            _stop_session(child, 0)
        if exit_fd is not None:
            os.close(exit_fd)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if out:
            out.close()


LIMIT_POLL_S = 0.1  # how often a stage's wall clock and memory are checked


def _pidfd(pid: int) -> int | None:
    """A pidfd of child ``pid`` (readable once it ends), or None without one (not Linux ≥ 5.3)."""
    import os

    try:
        return os.pidfd_open(pid)
    except (AttributeError, OSError):
        return None


def _wait_exit(exit_fd: int | None, timeout: float) -> None:
    """Sleep up to ``timeout`` s, less if the child of ``exit_fd`` (:func:`_pidfd`) ends first:
    a stage's end is seen at once, not at the next limit check (without a pidfd, the whole
    timeout)."""
    import select

    if exit_fd is None:
        time.sleep(timeout)
    else:
        select.select([exit_fd], [], [], timeout)


class _ForkedStage:
    """A stage running in a forked child: the part of ``subprocess.Popen`` supervision uses
    (``pid``, ``poll``, ``wait``, ``returncode``: the exit status, or −signal)."""

    def __init__(self, pid: int):
        self.pid, self.returncode = pid, None

    def poll(self) -> int | None:
        import os

        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        import subprocess

        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(f"stage process {self.pid}", timeout)
            time.sleep(0.01)
        return self.returncode


def _fork_stage(stage: str, src: str, d: Path, section: dict, threads: int, out: Any) -> _ForkedStage:
    """Fork a child that runs ``stage`` like ``python -m sdfbake.pipeline.stages STAGE`` would:
    in its own session, dying with this process, its output to ``out`` (an open log file or
    None), exit status 0 or 1 (``error.json`` written). Call it from a process that runs no
    native thread pool (a chain or shard job's main loop; a served chain's watcher thread only
    waits, and a fork keeps no thread but the caller's)."""
    import os
    import signal
    import traceback

    from sdfbake.pipeline.processes import die_with_parent, exit_forked

    fn = STAGES[stage][0]
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    pid = os.fork()
    if pid:
        return _ForkedStage(pid)
    rc = 1
    try:  # the child: never returns into the caller's frames
        os.setsid()
        die_with_parent()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        for sig in (signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_DFL)
        if out is not None:
            os.dup2(out.fileno(), 1)
            os.dup2(out.fileno(), 2)
        rc = run_guarded(stage, d, src, lambda: fn(src, d, section, threads), section)
    except BaseException:
        traceback.print_exc()
    finally:
        exit_forked(rc)


# What each stage imports that costs time (0.1–0.4 s each): a chain or shard job imports them
# once (warm_up) and its forked stage processes inherit them.
WARM_MODULES = {
    "repair": ("numpy", "scipy.sparse.csgraph", "pymeshlab", "sdfbake.pipeline.repair"),
    "sdf": ("sdfbake.renderer._core", "sdfbake.pipeline.sdf", "sdfbake.pipeline.config"),
    "tile": ("sdfbake.pipeline.tile", "sdfbake.pipeline.grid"),
    "samples": ("igl", "sdfbake.pipeline.samples"),
    "turntable": ("OpenImageIO", "PIL.Image", "PIL.ImageDraw", "scipy.spatial",
                  "sdfbake.renderer.turntable"),
    "validate": ("igl", "scipy.spatial",
                 "OpenImageIO", "PIL.Image", "PIL.ImageDraw", "sdfbake.pipeline.validate"),
}


def warm_up(stages: list[str]) -> None:
    """Import what ``stages`` need (:data:`WARM_MODULES`); a module that fails to import is
    left to its stage, which reports it."""
    import importlib

    for stage in stages:
        for module in WARM_MODULES.get(stage, ()):
            try:
                importlib.import_module(module)
            except Exception:  # the stage's own import raises it where it is reported
                log.debug("warm-up: cannot import %s", module, exc_info=True)


def _stop_session(child: Any, grace_s: float) -> None:
    """SIGTERM to the child's whole session (its workers too), SIGKILL after ``grace_s``."""
    import os
    import signal
    import subprocess

    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, None)):
        if sig == signal.SIGTERM and grace_s <= 0:
            continue
        try:
            os.killpg(child.pid, sig)
        except ProcessLookupError:
            pass
        try:
            child.wait(wait_s)
        except subprocess.TimeoutExpired:
            continue
        break
    # workers that outlived their leader still carry its process group
    try:
        os.killpg(child.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


# ---- stages: each takes (src, mesh_dir, config section, threads) ------------------------------

def stage_repair(src: str, d: Path, section: dict, threads: int) -> None:
    from sdfbake.pipeline.config import RepairConfig
    from sdfbake.pipeline.repair import repair_file

    section = dict(section)
    open_surfaces = section.pop("open_surfaces", "refuse")
    repair_file(src, d / "repaired.ply", d / "repair.json", RepairConfig(**section), open_surfaces)


def stage_sdf(src: str, d: Path, section: dict, threads: int) -> None:
    from sdfbake.pipeline.config import SdfConfig
    from sdfbake.pipeline.sdf import sdf_file

    sdf_file(d, dataclasses.replace(SdfConfig(**section), workers=threads), src, progress=_progress("sdf"))


def stage_tile(src: str, d: Path, section: dict, threads: int) -> None:
    from sdfbake.pipeline.config import TileConfig
    from sdfbake.pipeline.tile import tile_result_dir

    tile_result_dir(d, TileConfig(**section), src)


def stage_samples(src: str, d: Path, section: dict, threads: int) -> None:
    from sdfbake.pipeline.config import SamplesConfig
    from sdfbake.pipeline.samples import samples_file

    samples_file(d, SamplesConfig(**section), progress=_progress("samples"))


def stage_turntable(src: str, d: Path, section: dict, threads: int) -> None:
    from sdfbake.pipeline.config import RenderConfig
    from sdfbake.renderer.turntable import render_turntable

    # the whole folder is replaced: a re-render with fewer frames keeps none of the old ones
    with atomic_dir(d / "turntable") as tmp:
        render_turntable(d / "sdf.safetensors", tmp, RenderConfig(**section),
                         threads=threads, progress=_progress("turntable"))


def stage_validate(src: str, d: Path, section: dict, threads: int) -> None:
    from sdfbake.pipeline.config import ValidateConfig
    from sdfbake.pipeline.validate import validate_result_dir

    # validate_result_dir replaces the validation folder whole: no diffs of an older turntable
    validate_result_dir(d, ValidateConfig(**section), source=src, threads=threads)


# stage → (function, config section, the file that marks it complete)
STAGES: dict[str, tuple[Callable[[str, Path, dict, int], None], str, str]] = {
    "repair": (stage_repair, "repair", STAGE_MARKERS["repair"]),
    "sdf": (stage_sdf, "sdf", STAGE_MARKERS["sdf"]),
    "tile": (stage_tile, "tile", STAGE_MARKERS["tile"]),
    "samples": (stage_samples, "samples", STAGE_MARKERS["samples"]),
    "turntable": (stage_turntable, "render", STAGE_MARKERS["turntable"]),
    "validate": (stage_validate, "validate", STAGE_MARKERS["validate"]),
}
ORDER = list(STAGES)


def run_chain(name: str, src: str, d: Path, config: dict, stop_after: str, threads: int,
              warm: bool = False) -> dict:
    """Every stage of one mesh up to ``stop_after`` (the disabled optional ones left out,
    ``freshness.batch_stages``), skipping those whose outputs are current
    (:mod:`sdfbake.pipeline.freshness`: a shard job after a crash redoes only what was
    unfinished). Each stage runs supervised under its own limits. ``warm`` (the chain and shard
    jobs): in a fork of this process, which first imports what the stages to run need
    (:func:`warm_up`); only for a process that has run no native thread pool (TBB) itself,
    as a fork keeps none of its workers. Otherwise in a fresh interpreter. Returns a status
    dict. A stop by a signal ends the process (exit 128 + n)."""
    from sdfbake.pipeline import freshness
    from sdfbake.pipeline.config import from_dict

    # once per mesh: the limits of every stage (the workflow wrote the mapping from the config
    # it validated)
    cfg = from_dict(config, "config", schema_checked=True)
    log_dir = d / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    freshness.prune_stale(d, config, src, stop_after)
    stages = freshness.batch_stages(config, stop_after)
    if warm:
        warm_up([s for s in stages if s not in freshness.current_stages(d, config, src)])
    for stage in stages:
        current = freshness.current_stages(d, config, src)
        done = stage in current
        # the sdf → tile hand-over is temporary: a current tile needs no sdf_exact.npz
        if stage == "sdf" and done and not (d / "sdf_exact.npz").exists():
            done = "tile" in current
        if done:
            continue
        rc = run_supervised(stage, src, d, freshness.stage_section(config, STAGES[stage][1]), threads,
                            *cfg.stage_limits(stage), log_file=log_dir / f"{stage}.log", warm=warm)
        log.info("%s: %s ended (exit %d)", name, stage, rc)
        if rc >= 128:
            raise SystemExit(rc)
        if rc != 0:
            return {"name": name, "status": "failed", "stage": stage}
    if ORDER.index(stop_after) >= ORDER.index("tile"):
        (d / "sdf_exact.npz").unlink(missing_ok=True)
    return {"name": name, "status": "ok"}


def run_shard(shard_file: Path, config_file: Path, out: Path, threads: int) -> int:
    """A shard job: the chain for each of its meshes in turn; ``out`` lists how each ended."""
    import yaml

    meshes = json.loads(shard_file.read_text())
    config = yaml.safe_load(config_file.read_text())
    stop_after = config.get("stop_after", "validate")
    root = out.parent.parent  # <output>/shards/<k>.json
    statuses = []
    for i, (name, src) in enumerate(meshes):
        log.info("shard %s: mesh %d/%d: %s", shard_file.stem, i + 1, len(meshes), name)
        statuses.append(run_chain(name, src, root / name, config, stop_after, threads, warm=True))
    write_json(out, {"meshes": statuses})
    return 0


def _progress(stage: str) -> Callable[[int, int, str], None]:
    last = [0.0]

    def report(done: int, total: int, phase: str = "") -> None:
        now = time.perf_counter()
        if now - last[0] > 2.0 or done == total:
            last[0] = now
            log.info("%s %s: %d/%d (%.0f%%)", stage, phase, done, total, 100.0 * done / max(1, total))

    return report


def main(argv: list[str] | None = None) -> int:
    from sdfbake.pipeline.processes import single_threaded_blas

    single_threaded_blas()  # before a stage imports numpy (a Snakemake job started here too)
    p = argparse.ArgumentParser(prog="python -m sdfbake.pipeline.stages", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    for name in ORDER:
        q = sub.add_parser(name, help=f"the {name} stage of one mesh")
        q.add_argument("--src", required=True, help="the original mesh file")
        q.add_argument("--out-dir", type=Path, required=True, help="<output>/<name>")
        q.add_argument("--cfg", default="{}", help="the stage's config section, JSON")
        q.add_argument("--threads", type=int, default=1)
        q.add_argument("--timeout-s", type=float, default=0, help="kill the stage past this")
        q.add_argument("--mem-mb", type=float, default=0, help="kill the stage past this RSS")
    ch = sub.add_parser("chain", help="every stage of one mesh, in one warm process")
    ch.add_argument("--src", required=True, help="the original mesh file")
    ch.add_argument("--out-dir", type=Path, required=True, help="<output>/<name>")
    ch.add_argument("--config", type=Path, required=True, help="the workflow config (YAML)")
    ch.add_argument("--threads", type=int, default=1)
    sh = sub.add_parser("shard", help="every stage of a shard of meshes")
    sh.add_argument("--shard-file", type=Path, required=True, help="JSON list of [name, source]")
    sh.add_argument("--config", type=Path, required=True, help="the workflow config (YAML)")
    sh.add_argument("--out", type=Path, required=True, help="<output>/shards/<k>.json")
    sh.add_argument("--threads", type=int, default=1)
    sv = sub.add_parser("serve", help="a fork server for a local bake's chain jobs "
                        "(sdfbake.pipeline.forkserver)")
    sv.add_argument("--fd", type=int, required=True, help="the listening Unix socket")
    sv.add_argument("--stages", default="", help="what to import first: stages, comma-separated")
    args = p.parse_args(argv)
    if args.command == "chain":  # in a fork of the bake's warm server, when it has one
        from sdfbake.pipeline.forkserver import run_remote

        rc = run_remote(sys.argv[1:] if argv is None else list(argv))
        if rc is not None:
            return rc
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.command == "serve":
        from sdfbake.pipeline.forkserver import serve

        return serve(args.fd, [s for s in args.stages.split(",") if s])
    if args.command == "shard":
        return run_shard(args.shard_file, args.config, args.out, args.threads)
    if args.command == "chain":
        import yaml

        config = yaml.safe_load(args.config.read_text())
        status = run_chain(args.out_dir.name, args.src, args.out_dir, config,
                           config.get("stop_after", "validate"), args.threads, warm=True)
        return 0 if status["status"] == "ok" else 1
    fn = STAGES[args.command][0]
    section = json.loads(args.cfg)
    if args.timeout_s > 0:
        return run_supervised(args.command, args.src, args.out_dir, section, args.threads,
                              args.timeout_s, args.mem_mb)
    return run_guarded(args.command, args.out_dir, args.src,
                       lambda: fn(args.src, args.out_dir, section, args.threads), section)


if __name__ == "__main__":
    sys.exit(main())
