"""The core's clock right now, measured: a chain of dependent integer adds (one per cycle on any
out-of-order core), compiled once with the system C compiler and timed for ~20 ms.

The machines we benchmark on are virtual, and their cores do not keep one speed: over the
rounds of one render case the probe read anywhere from 1.20 to 2.36 GHz on the 2-core VM of
BENCHMARKS.md. A time means little without the clock it ran at, so bench_render.py probes
before every round and reports each configuration's clock beside its rays/s (and rays per
clock cycle, which does not move with it), and bench_bake.py probes before and after each bake.
``cpu_seconds()`` is the other figure that a moving clock leaves readable: what a run cost the
process on all its threads (bench_turntable.py, bench_validate.py).

    from clock_probe import ClockProbe, cpu_seconds
    probe = ClockProbe()      # None-safe: probe.ghz() returns None where no compiler is found
    ghz = probe.ghz()
"""

from __future__ import annotations

import ctypes
import logging
import resource
import shutil
import subprocess
import time
from pathlib import Path

log = logging.getLogger("clock_probe")

HERE = Path(__file__).resolve().parent
BUILD = HERE / "results" / "cache"

# Four dependent adds per iteration, each fenced by an empty asm that keeps the compiler from
# folding them (no instruction of its own): 4 cycles per iteration on any core that issues one
# dependent integer add per cycle; the loop counter runs in parallel.
SOURCE = r"""
#include <stdint.h>
uint64_t sdfbake_add_chain(uint64_t n) {
    uint64_t x = 0;
    for (uint64_t i = 0; i < n; ++i) {
        x += 1; __asm__ volatile("" : "+r"(x));
        x += 1; __asm__ volatile("" : "+r"(x));
        x += 1; __asm__ volatile("" : "+r"(x));
        x += 1; __asm__ volatile("" : "+r"(x));
    }
    return x;
}
"""


class ClockProbe:
    """Dependent-add clock probe: ghz() is the clock of the calling thread's core over ~20 ms."""

    def __init__(self, iterations: int = 10_000_000):
        self.iterations = iterations
        self._fn = None
        cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
        if cc is None:
            log.warning("clock probe: no C compiler found; clocks are not reported")
            return
        BUILD.mkdir(parents=True, exist_ok=True)
        src, lib = BUILD / "clock_probe.c", BUILD / "clock_probe.so"
        if not lib.exists() or not src.exists() or src.read_text() != SOURCE:
            src.write_text(SOURCE)
            tmp = lib.with_name(".clock_probe.so.tmp")
            subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(tmp), str(src)], check=True)
            tmp.replace(lib)
        fn = ctypes.CDLL(str(lib)).sdfbake_add_chain
        fn.argtypes, fn.restype = [ctypes.c_uint64], ctypes.c_uint64
        if (count := fn(1000)) != 4000:  # the chain must count: otherwise the compiler changed it
            log.warning("clock probe: the add chain does not count (%d); clocks are not reported", count)
            return
        fn(self.iterations // 10)  # warm-up: the page, the branch predictor
        self._fn = fn

    def ghz(self) -> float | None:
        """Adds per nanosecond over one timed chain (the better of two: a preemption in one only
        lowers it)."""
        if self._fn is None:
            return None
        best = float("inf")
        for _ in range(2):
            t0 = time.perf_counter_ns()
            self._fn(self.iterations)
            best = min(best, time.perf_counter_ns() - t0)
        return 4 * self.iterations / best


def cpu_seconds() -> float:
    """CPU seconds (user + system) this process has used so far, all its threads."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime
