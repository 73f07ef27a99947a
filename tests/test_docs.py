"""The generated pages are current, every config key is documented, and the docs say what is
true now (no development history: that lives in git log)."""

from __future__ import annotations

import importlib.util
import re
import subprocess
from pathlib import Path

import pytest

from sdfbake.pipeline.config import load_schema, reference_markdown

ROOT = Path(__file__).resolve().parent.parent


def _leaves(schema: dict, prefix: str = ""):
    for key, sub in schema.get("properties", {}).items():
        name = f"{prefix}{key}"
        if sub.get("type") == "object" and "properties" in sub:
            yield from _leaves(sub, name + ".")
        else:
            yield name, sub


def test_config_reference_is_generated_from_the_schema():
    assert (ROOT / "configs" / "README.md").read_text() == reference_markdown(), "run `make docs`"


def test_every_config_key_is_documented():
    page = (ROOT / "configs" / "README.md").read_text()
    for name, sub in _leaves(load_schema()):
        assert str(sub.get("description", "")).strip(), f"{name}: no description in pipeline/schema.yaml"
        assert "default" in sub, f"{name}: no default in pipeline/schema.yaml"
        assert f"| `{name}` |" in page, f"{name}: missing from configs/README.md"


def test_benchmarks_page_regenerates_from_the_results():
    spec = importlib.util.spec_from_file_location("run_all", ROOT / "bench" / "run_all.py")
    run_all = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_all)
    assert (ROOT / "BENCHMARKS.md").read_text() == run_all.summary_text(), "run `make docs`"


HISTORY = re.compile(r"session\s+[0-9]|throw-?away|/tmp/|\bcommit [0-9a-f]{7,}\b", re.IGNORECASE)


def test_docs_do_not_narrate_their_history():
    try:
        files = subprocess.run(["git", "ls-files", "*.md"], cwd=ROOT, capture_output=True, text=True,
                               check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    hits = []
    for f in files:
        for i, line in enumerate((ROOT / f).read_text().splitlines(), 1):
            if HISTORY.search(line):
                hits.append(f"{f}:{i}: {line.strip()[:80]}")
    assert not hits, "\n".join(hits)
