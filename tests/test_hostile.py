"""Hostile input through the real stage chain (``run_chain`` up to ``tile``, resolution 64).

The corpus (tests/hostile_corpus.py) is generated, seeded, never downloaded. The whole corpus
runs as one batch, in order, in one folder tree — as a shard job would — so a case that
poisoned the process (a crash, a leaked memory limit, a stale file) would break the cases
after it. Then each case is judged on its own: a correct grid (loads with its checksum,
negative inside, positive outside, outward winding), or a clear error (error.json naming the
file and the reason, no traceback, no internal error), and nothing half-written.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hostile_corpus import build_corpus, check_case, run_case

CASES = build_corpus()


@pytest.fixture(scope="module")
def batch(tmp_path_factory) -> dict[str, dict]:
    root: Path = tmp_path_factory.mktemp("hostile")
    return {case.name: run_case(case, root) for case in CASES}


def test_corpus_is_deterministic():
    again = build_corpus()
    assert [(c.name, c.data) for c in again] == [(c.name, c.data) for c in CASES]
    assert len({c.name for c in CASES}) == len(CASES)


def test_batch_runs_every_case(batch):
    assert list(batch) == [c.name for c in CASES]
    assert all(r["status"]["status"] in ("ok", "failed") for r in batch.values())
    # the controls at both ends bake: nothing before them broke the batch
    assert batch["control_sphere.obj"]["status"]["status"] == "ok"
    assert CASES[-1].name == "control_end.ply" and batch["control_end.ply"]["status"]["status"] == "ok"


@pytest.mark.parametrize("name", [c.name for c in CASES])
def test_case(batch, name):
    problems = check_case(batch[name])
    assert not problems, f"{name}: " + "; ".join(problems)


def test_rerun_after_failure_is_clean(batch, tmp_path):
    """A failed mesh dir, run again, fails the same way and still holds no partial output."""
    first = batch["truncated_binary.ply"]
    case = first["case"]
    again = run_case(case, first["dir"].parent.parent)
    assert again["status"] == first["status"]
    assert not check_case(again)
