import json
import re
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



NOT_YET_REWRITTEN: set[str] = set()
"""Results files still as an earlier command wrote them, before their benchmark script existed (re-run the
script to rewrite one, then take it out of this set)."""


def test_every_results_file_names_the_benchmark_script_that_writes_it():

    for path in sorted((ROOT / "benchmarks" / "results").glob("*.json")):
        record = json.loads(path.read_text())
        command = record.get("command", "") if isinstance(record, dict) else ""
        if path.name in NOT_YET_REWRITTEN:
            assert not command.startswith("python benchmarks/"), f"{path.name} is rewritten: take it out of the set"
            continue
        assert command.startswith("python benchmarks/"), f"{path.name}: no benchmark command ({command[:60]!r})"
        script = ROOT / command.split()[1]
        assert script.is_file(), f"{path.name}: {script.name} does not exist"


PAPER, SETTING, DERIVED = "the paper's", "a setting, a size or a bound", "derived from two values of the results"
HISTORY = "measured at an earlier commit; no results file keeps it"
NOT_FROM_RESULTS = {
    "ablation.md": {"only 0.21 above": DERIVED},
    "audit.md": {"WIC within 1e-4": SETTING, "local model within 1e-6": SETTING},
    "behavior.md": {"3.5 min to train P_t": HISTORY},
    "evidence.md": {"p = 1e-12": "an example", "as it does is 1e-12": "an example", "(5.4e-20)": SETTING,
                    "p = 1e-16 and eight innocent models p = 0.35-0.76": HISTORY},
    "families.md": {"Beta(1.5, 1)": SETTING, "their model 0.9999 COPY": HISTORY},
    "libero.md": {"(delta 0.05)": SETTING, "the margin is 0.35": DERIVED, "margin at 0.22": DERIVED,
                  "(2.1 GB)": SETTING, "about 1.1 s": HISTORY, "about 4.4 s": HISTORY, "landed 0.4 m": HISTORY,
                  "4000 steps 13.8 minutes": HISTORY, "12.7 minutes on 2 cores": HISTORY,
                  "5.9 verification": HISTORY, "benchmark below: 4.9": HISTORY, "3.6 hours": HISTORY,
                  "base 13.8": HISTORY, "1.5-2.1 minutes": HISTORY, "false-claim rate 0.040": HISTORY,
                  "(0.992, COPY) and not ours (0.017)": HISTORY},
    "robustness.md": {"(0.035 and 0.105 under the first training's": HISTORY, "instead of 0.627": HISTORY,
                      "0.222 (null-noise-1)": HISTORY, "from 0.086 and 0.222": HISTORY, "2.5 minutes here": HISTORY,
                      "score 0.335 (null-clean-1) and 0.503": HISTORY, "released model 0.9991-0.9999": HISTORY},
    "speed.md": {"fine-tunes 14.9": HISTORY, "co-training both keys 4.5": HISTORY, "from the 57.7 minutes": HISTORY,
                 "WIC 0.991 and 0.997, every other model at most 0.004": HISTORY, "cost 1.75 s": HISTORY,
                 "29.0 minutes at f936504": HISTORY, "5.2-5.3 minutes": HISTORY},
    "verification.md": {"18.4 for the data": HISTORY, "4.4 for co-training": HISTORY, "of 0.0068: COPY": HISTORY,
                        "from 0.081": HISTORY, "31.3 minutes": HISTORY, "took 21.0 minutes": HISTORY,
                        "scored 0.9996": HISTORY},
}
"""Prose numbers that no results file holds, by doc: the words around each (which must still be in the doc) and
why (the paper's, a setting or a size, or a measurement of an earlier commit that no results file keeps)."""
NUMBER = re.compile(r"(?<![\w.\-])(\d+\.\d+(?:e-?\d+)?|\d+e-?\d+)(%?)(?![\w%]|\.\d)")


def _leaves(value):
    if isinstance(value, dict):
        for v in value.values():
            yield from _leaves(v)
    elif isinstance(value, list):
        for v in value:
            yield from _leaves(v)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield float(value)


def _shown(text: str, percent: bool, values: list[float]) -> bool:
    """Whether the number ``text`` (as printed, with its precision) is one of ``values`` rounded the same way."""
    x = float(text)
    if "e" in text:
        mantissa = text.split("e")[0]
        digits = len(mantissa.split(".")[1]) if "." in mantissa else 0
        return any(v > 0 and float(f"{v:.{digits}e}") == x or v == round(v) < 0 and 10.0 ** v == x for v in values)
    digits = len(text.split(".")[1])
    scale = 100.0 if percent else 1.0
    return any(round(v * scale, digits) == round(x, digits) for v in values)


def _prose(text: str):
    """(line, number, percent) of every decimal number outside code, tables and rendered markers."""
    in_code = False
    for line in text.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        if in_code or line.startswith(("```", "|")):
            continue
        line = re.sub(r"<!-- v:.*?<!-- /v -->|`[^`]*`|Section \d+\.\d+", "", line)  # (the paper's sections)
        for m in NUMBER.finditer(line):
            yield line, m.group(1), bool(m.group(2))


def test_prose_numbers_are_values_of_the_results_their_doc_cites():
    """Every decimal number in the prose of README.md and docs/ is a value, as printed, of a results file that the
    doc cites (by name or by the benchmark command that writes it), or is listed in NOT_FROM_RESULTS with why: a
    number left behind when its results file is measured again fails here. (A number that happens to equal
    another value of the cited files passes: the rendered ``<!-- v: -->`` markers are the strict check.)"""
    results = {p.name: json.loads(p.read_text()) for p in (ROOT / "benchmarks" / "results").glob("*.json")}
    writers = {name: r.get("command", "").split()[1:2] for name, r in results.items() if isinstance(r, dict)}
    unsourced = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = doc.read_text()
        cited = set(re.findall(r"[a-z_0-9]+\.json", text)) | \
            {name for name, w in writers.items() if w and w[0] in text}
        values = [v for name in cited & set(results) for v in _leaves(results[name])]
        allowed = NOT_FROM_RESULTS.get(doc.name, {})
        for words in allowed:
            assert words in text, f"{doc.name}: NOT_FROM_RESULTS lists {words!r}, no longer in the doc"
        for line, number, percent in _prose(text):
            if not _shown(number, percent, values) and not any(number in w and w in line for w in allowed):
                unsourced.append(f"{doc.name}: {number}{'%' * percent} in {line.strip()[:90]!r}")
    assert not unsourced, f"{len(unsourced)} prose numbers in no cited results file:\n" + "\n".join(unsourced)


def test_every_paper_table_is_in_docs_paper_and_renders_without_its_results():
    """docs/paper.md holds each of experiments/paper.py's tables, and each renders (saying what is missing) before
    its results file exists, as on a fresh clone before the benchmarks ran."""
    from guardvla.experiments.paper import TABLES

    text = (ROOT / "docs" / "paper.md").read_text()
    for name, table in TABLES.items():
        assert f"<!-- table:{name} -->" in text, name
        assert "not measured yet" in table(lambda file: None) or name == "paper_table8", name
