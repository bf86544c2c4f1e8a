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

