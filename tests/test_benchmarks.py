"""The benchmark scripts are thin entry points over guardvla.experiments: each answers --help, none is long or
edits sys.path, and no test imports one (a script's method belongs in the package)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p for p in (ROOT / "benchmarks").glob("*.py"))
MAX_LINES = 120
LONG_YET: set[str] = set()
"""Scripts over MAX_LINES (none now: a script's method lives in guardvla.experiments)."""


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_a_benchmark_script_is_a_thin_entry_point(script):
    text = script.read_text()
    assert "sys.path.insert" not in text and "sys.path.append" not in text, script.name
    long = len(text.splitlines()) > MAX_LINES
    assert long == (script.name in LONG_YET), f"{script.name}: {len(text.splitlines())} lines (LONG_YET: update it)"


@pytest.mark.parametrize("script", [s for s in SCRIPTS if s.name != "render_tables.py"], ids=lambda p: p.name)
def test_a_benchmark_script_answers_help(script):
    r = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "usage" in r.stdout.lower(), (script.name, r.stderr[-400:])


def test_no_test_imports_a_benchmark_script():
    """Tests may run a script (a subprocess, as a user does), never import one."""
    banned = ("spec_from_file_location", "load_benchmark", "bench_module", "sys.path.insert")
    for t in (ROOT / "tests").glob("*.py"):
        if t.name != "test_benchmarks.py":
            text = t.read_text()
            assert not [b for b in banned if b in text], t.name
