"""Did the surrogate attack fool its own detector? The attacker's view of a robustness report's ``surrogate`` row.

    python benchmarks/surrogate_check.py [--report benchmarks/results/robustness_causal.json] [--frames 512]

The ``surrogate`` attack (guardvla/attacks/surrogate) co-trains a detector (P_t', H_c') of its own and does not
keep it. For each seed of the row this re-makes that detector from what the attack's folder holds (its config,
the attacker's clean models under work/, the dataset and the source checkpoint: the co-training is bitwise
reproducible on one machine, and the score it reached on the released model is checked against the one
attack.json recorded), then scores, on ``--frames`` ordinary frames of the attacker's dataset that its
co-training did not draw, the released model, the attacked model and the attacker's clean models. Next to the
owner's WIC of the attacked model (the report's), it tells whether the attack removed what the surrogate reads
and whether that is what the owner's detector reads. Writes benchmarks/results/surrogate_check.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"

from guardvla.experiments.surrogate import check_seed  # noqa: E402


def main() -> int:
    from guardvla.precision import machine_record

    import os

    from guardvla.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--report", default=str(RESULTS / "robustness_causal.json"))
    p.add_argument("--row", default="surrogate")
    p.add_argument("--frames", type=int, default=512)
    p.add_argument("--out", default=str(RESULTS / "surrogate_check.json"))
    args = p.parse_args()
    if args.frames < 1:
        raise SystemExit("--frames must be >= 1")
    report = json.loads(Path(args.report).read_text())
    row = next((r for r in report.get("attacks", []) if r["name"] == args.row), None)
    if row is None:
        raise SystemExit(f"{args.report} has no row {args.row!r}")
    seeds = []
    for entry in row["per_seed"]:
        seeds.append(check_seed(entry, args.frames))
        print(json.dumps(seeds[-1]), flush=True)
    atomic_write_json(args.out, {
        "benchmark": "surrogate_check", "command": " ".join(["python benchmarks/surrogate_check.py", *sys.argv[1:]]),
        "report": os.path.relpath(Path(args.report).resolve(), ROOT), "row": args.row, "run": report.get("run"),
        "key_digest": report.get("key_digest"),
        "machine": machine_record(), "seeds": seeds})
    return 0


if __name__ == "__main__":
    sys.exit(main())
