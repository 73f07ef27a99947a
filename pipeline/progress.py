"""What a running bake shows: per-stage counts, running meshes, elapsed and ETA, failures.

The state is read from the output folder and the process table, never from the workflow
engine's log: a stage is *done* for a mesh when its provenance record exists
(:mod:`sdfbake.pipeline.freshness`), *failed* when ``error.json`` appeared during this run, and
*running* while a ``sdfbake.pipeline.stages <stage> --out-dir <mesh dir>`` process lives (for
a ``chain`` process: its first stage not done).

Two views: :class:`LiveView` (a ``rich`` live panel, on a terminal) and :class:`LineView`
(one line per event, for logs and pipes). Both print failures as they happen.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from sdfbake.pipeline.freshness import OPTIONAL, ORDER, record_path


@dataclass
class BatchState:
    """One look at a batch. ``done[stage]`` and ``failed`` hold mesh names."""

    stages: list[str]
    names: list[str]
    done: dict[str, set[str]] = field(default_factory=dict)
    failed: dict[str, tuple[str, str]] = field(default_factory=dict)  # name → (stage, message)
    running: dict[str, str] = field(default_factory=dict)  # name → stage

    @property
    def steps_total(self) -> int:
        """Stage runs the batch needs (a failed mesh needs none after its failure)."""
        return sum(len(self.stages) if n not in self.failed else
                   sum(n in self.done[s] for s in self.stages) for n in self.names)

    @property
    def steps_done(self) -> int:
        return sum(len(v) for v in self.done.values())


def running_stages(processes: list[Any]) -> dict[str, str]:
    """mesh name → stage, from the command lines of the stage processes among ``processes``."""
    out: dict[str, str] = {}
    for p in processes:
        try:
            argv = p.cmdline()
        except Exception:  # gone meanwhile
            continue
        if "sdfbake.pipeline.stages" not in argv or "--out-dir" not in argv:
            continue
        i = argv.index("sdfbake.pipeline.stages")
        if i + 1 < len(argv) and (argv[i + 1] in ORDER or argv[i + 1] == "chain"):
            out[Path(argv[argv.index("--out-dir") + 1]).name] = argv[i + 1]
    return out


def scan(out_dir: Path, names: list[str], stop_after: str, since: float,
         processes: list[Any] = (), stages: list[str] | None = None) -> BatchState:
    """The batch as it stands; ``since`` (epoch seconds): failures older than this are ignored.
    ``stages``: those the batch runs (``freshness.batch_stages``; default every stage of
    ``ORDER`` up to ``stop_after`` but the optional ones)."""
    import json

    if stages is None:
        stages = [s for s in ORDER[: ORDER.index(stop_after) + 1] if s not in OPTIONAL]
    state = BatchState(stages, list(names), {s: set() for s in stages})
    for name in names:
        d = out_dir / name
        for s in stages:
            if record_path(d, s).exists():
                state.done[s].add(name)
        err = d / "error.json"
        try:
            if err.stat().st_mtime >= since:
                e = json.loads(err.read_text())
                state.failed[name] = (e.get("stage", "?"), e.get("message", ""))
        except (OSError, ValueError):
            pass
    state.running = running_stages(list(processes))
    for name, stage in state.running.items():
        if stage == "chain":  # a mesh's chain job (and its forked stages) runs its next stage
            state.running[name] = next((s for s in stages if name not in state.done[s]), stages[-1])
    return state


def shown_path(path: str | Path) -> str:
    """``path`` relative to the working folder when it lies inside it, else as it is."""
    import os

    p = Path(path)
    try:
        return str(p.relative_to(Path.cwd()))
    except ValueError:
        return os.fspath(p)


def _clock(seconds: float) -> str:
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 \
        else f"{seconds // 60}:{seconds % 60:02d}"


def eta_seconds(state: BatchState, done_at_start: int, elapsed: float) -> float | None:
    """Remaining time at this run's pace so far; None until a step has finished."""
    made = state.steps_done - done_at_start
    if made <= 0 or elapsed <= 0:
        return None
    return max(0.0, state.steps_total - state.steps_done) * elapsed / made


class LineView:
    """Plain lines: one per finished stage of a mesh and per failure."""

    def __init__(self, out_dir: Path, stream: TextIO = sys.stdout, quiet: bool = False):
        self.out_dir, self.stream, self.quiet = out_dir, stream, quiet
        self.t0 = time.monotonic()
        self.seen_done: set[tuple[str, str]] = set()
        self.seen_failed: set[str] = set()

    def start(self, state: BatchState) -> None:
        self.seen_done = {(s, n) for s, names in state.done.items() for n in names}
        self.seen_failed = set(state.failed)

    def _say(self, text: str) -> None:
        print(f"[{_clock(time.monotonic() - self.t0):>5}] {text}", file=self.stream, flush=True)

    def update(self, state: BatchState) -> None:
        for s in state.stages:
            for n in sorted(state.done[s]):
                if (s, n) not in self.seen_done:
                    self.seen_done.add((s, n))
                    if not self.quiet:
                        self._say(f"{n}: {s} done ({len(state.done[s])}/{len(state.names)})")
        for n in sorted(state.failed):
            if n not in self.seen_failed:
                self.seen_failed.add(n)
                stage, message = state.failed[n]
                self._say(f"{n}: FAILED in {stage}: {message} "
                          f"(log: {shown_path(self.out_dir / n / 'logs' / f'{stage}.log')})")

    def stop(self) -> None:
        pass


class LiveView(LineView):
    """A ``rich`` live panel: a bar per stage, the running meshes, elapsed and ETA."""

    def __init__(self, out_dir: Path, stream: TextIO = sys.stdout, quiet: bool = False):
        from rich.console import Console
        from rich.live import Live

        super().__init__(out_dir, stream, quiet)
        self.console = Console(file=stream)
        self.live = Live(console=self.console, refresh_per_second=4, transient=True)
        self.done_at_start = 0
        self.running_since: dict[tuple[str, str], float] = {}

    def start(self, state: BatchState) -> None:
        super().start(state)
        self.done_at_start = state.steps_done
        self.live.start()
        self.live.update(self._panel(state))

    def _say(self, text: str) -> None:
        self.console.print(f"[{_clock(time.monotonic() - self.t0):>5}] {text}",
                           markup=False, highlight=False)

    def update(self, state: BatchState) -> None:
        # finished stages are shown by the bars; only failures are printed above them
        self.quiet, quiet = True, self.quiet
        try:
            super().update(state)
        finally:
            self.quiet = quiet
        now = time.monotonic()
        self.running_since = {k: self.running_since.get(k, now) for k in state.running.items()}
        self.live.update(self._panel(state))

    def _panel(self, state: BatchState) -> Any:
        from rich.console import Group
        from rich.progress_bar import ProgressBar
        from rich.table import Table
        from rich.text import Text

        elapsed = time.monotonic() - self.t0
        eta = eta_seconds(state, self.done_at_start, elapsed)
        head = Text(f"{len(state.names)} meshes → {shown_path(self.out_dir)}   elapsed {_clock(elapsed)}"
                    f"   ETA {_clock(eta) if eta is not None else '–'}"
                    f"   failed {len(state.failed)}", style="bold")
        bars = Table.grid(padding=(0, 1))
        total = len(state.names)
        for s in state.stages:
            n = len(state.done[s])
            bars.add_row(Text(f"{s:<10}"), ProgressBar(total=max(1, total), completed=n, width=40),
                         Text(f"{n}/{total}"),
                         Text(f"running {sum(v == s for v in state.running.values())}", style="dim"))
        now = time.monotonic()
        running = ", ".join(f"{n} ({s} {_clock(now - t)})" for (n, s), t in
                            sorted(self.running_since.items())[:8]) or "–"
        more = len(self.running_since) - 8
        return Group(head, bars, Text("running: " + running + (f" and {more} more" if more > 0
                                                               else ""), style="cyan"))

    def stop(self) -> None:
        self.live.stop()
