import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_tables_match_results():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "render_tables.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout


def test_the_readme_is_short_and_starts_with_commands():
    """A newcomer's README: at most 150 lines, a command block within the first 40, the quickstart and the
    results linked (and there)."""
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines (at most 150; results belong in docs/results.md)"
    first_block = next(i for i, line in enumerate(lines) if line.startswith("```"))
    assert first_block < 40, f"the first command block starts at line {first_block + 1}"
    text = "\n".join(lines)
    for doc in ("docs/quickstart.md", "docs/results.md", "docs/img/swap-and-detect.svg"):
        assert doc in text and (ROOT / doc).is_file(), doc



NOT_YET_REWRITTEN = {"stegastamp_train.json"}
"""Results files still as an earlier command wrote them, before their benchmark script existed (re-run the
script to rewrite one, then take it out of this set)."""


def test_every_results_file_names_the_benchmark_script_that_writes_it():
    import json

    for path in sorted((ROOT / "benchmarks" / "results").glob("*.json")):
        record = json.loads(path.read_text())
        command = record.get("command", "") if isinstance(record, dict) else ""
        if path.name in NOT_YET_REWRITTEN:
            assert not command.startswith("python benchmarks/"), f"{path.name} is rewritten: take it out of the set"
            continue
        assert command.startswith("python benchmarks/"), f"{path.name}: no benchmark command ({command[:60]!r})"
        script = ROOT / command.split()[1]
        assert script.is_file(), f"{path.name}: {script.name} does not exist"
