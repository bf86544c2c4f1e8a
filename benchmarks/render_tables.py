"""Rewrite the results tables in README.md and docs/ from benchmarks/results/*.json (run after any benchmark).

    python benchmarks/render_tables.py [--check]

Each table sits between ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->``; --check exits 1 when the README
differs from what the result files give (a test runs it, so the README cannot drift from the results).
"""

from __future__ import annotations

import argparse
import importlib
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DOCS = (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")))


def benign() -> str | None:
    """The benign table from the three benign reports there are (experiments/benign.table)."""
    from guardvla.experiments.benign import table

    reports = [(label, load(name)) for name, label in (
        ("benign.json", "from the base model"), ("benign_scratch.json", "from scratch"),
        ("benign_short1500.json", "from the base model"))]
    return table([(label, r) for label, r in reports if r is not None])


def study(module: str, fn: str, file: str):
    """A table of a study: ``guardvla.experiments.<module>.<fn>`` (or a dotted module's) of its results file."""
    def table() -> str | None:
        r, mod = load(file), module if "." in module else f"guardvla.experiments.{module}"
        return None if r is None else getattr(importlib.import_module(mod), fn)(r)
    return table


def load(file: str) -> dict | None:
    """A results file, or None when it was not made yet (its table stays as it is)."""
    return json.loads((RESULTS / file).read_text()) if (RESULTS / file).is_file() else None


STUDY_TABLES = {  # table name -> (study module, its table function, the results file it reads)
    **{n: (n, "table", f"{n}.json") for n in (
        "precision", "libero", "libero_experts", "behavior", "families", "ablation", "sensitivity", "baselines", "carriers",
        "verification", "causal", "imprint_probe", "robustness_parts", "audit_load", "own_data", "adversary")},
    "fuzz": ("guardvla_fuzz.harness", "summary_table", "fuzz.json"), "evidence": ("evidence", "full_table", "evidence.json"),
    "evidence_summary": ("evidence", "summary_table", "evidence.json"), "demo": ("fresh_clone", "table", "demo.json"),
    **{n: ("verification", f"{n}_table", "verification.json") for n in ("detectors", "diagnostics")},
    **{f"ablation{s}": ("ablation", "table", f"ablation{s}.json") for s in ("_ordinary", "_head_steps")},
    "ablation_separability": ("ablation", "separability_table", "ablation.json"),
    "causal_models": ("causal", "models_table", "causal.json"), "causal_actions": ("causal", "actions_table", "causal.json"),
    **{f"robustness{s}": ("robustness", "table", f"robustness{s}.json")
       for s in ("", "_high_lr_negatives", "_causal", "_default")},
    "robustness_summary_default": ("robustness", "summary_table", "robustness_default.json"),
    "frontier": ("frontier", "table", "frontier.json"), "frontier_summary": ("frontier", "summary_table", "frontier.json"),
    "frontier_multi_key": ("multikey", "table", "frontier.json"), "frontier_one_key": ("multikey", "one_key_table", "frontier.json"),
    **{f"robustness_covering{s}": ("robustness", "covering_table", f"robustness{s}.json")
       for s in ("", "_high_lr_negatives", "_causal", "_default")},
}


def paper() -> dict:
    """docs/paper.md's tables: the paper's numbers beside ours from the results files (experiments/paper.py)."""
    from guardvla.experiments.paper import TABLES as PAPER
    return {name: (lambda fn=fn: fn(load)) for name, fn in PAPER.items()}


TABLES = {"benign": benign, **{name: study(*spec) for name, spec in STUDY_TABLES.items()}, **paper()}
STUDY_VALUES = {"demo": ("fresh_clone", "values", "demo.json"), "ablation": ("ablation", "values", "ablation.json"),
                "evidence": ("evidence", "values", "evidence.json"), "robustness_default": (
                    "robustness", "values", "robustness_default.json"),
                "stegastamp_train": ("carriers", "stegastamp_values", "stegastamp_train.json"),
                **{f"benign{s}": ("benign", "values", f"benign{s}.json") for s in ("", "_scratch", "_short1500")}}
"""Prose numbers: ``<!-- v:STUDY.NAME -->text<!-- /v -->`` becomes ``values(results)[NAME]`` of the study."""


def render(text: str) -> str:
    for study_name, (module, fn, file) in STUDY_VALUES.items():
        got = study(module, fn, file)()
        if got is None:
            continue

        def value(m, got=got, study_name=study_name):
            if m.group(1) not in got:
                raise SystemExit(f"<!-- v:{study_name}.{m.group(1)} -->: {module}.{fn} has no value {m.group(1)!r}")
            return f"<!-- v:{study_name}.{m.group(1)} -->{got[m.group(1)]}<!-- /v -->"
        text = re.sub(rf"<!-- v:{study_name}\.([\w.-]+) -->.*?<!-- /v -->", value, text)
    for name, fn in TABLES.items():
        body = fn()
        if body is None:
            continue
        pat = re.compile(rf"(<!-- table:{name} -->\n).*?(<!-- /table:{name} -->)", re.S)
        text = pat.sub(lambda m: m.group(1) + body + "\n" + m.group(2), text)
    return text


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()
    stale = []
    for doc in DOCS:
        old = doc.read_text()
        new = render(old)
        if new != old:
            stale.append(doc.name)
            if not args.check:
                doc.write_text(new)
    if args.check and stale:
        print(f"{', '.join(stale)}: tables differ from benchmarks/results; run python benchmarks/render_tables.py")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
