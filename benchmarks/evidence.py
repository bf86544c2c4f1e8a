"""The exact p-value on fresh models: the owner's watermarked models and 25 innocent models of 11 recipes.

    python benchmarks/evidence.py [--preset default] [--only NAME ...] [--out benchmarks/results/evidence.json]

Trains every row of guardvla.experiments.evidence (resumable: finished models and rows are reused while the
owner's imprint key in runs/<preset>-evidence/imprint-keys.json is the same), verifies each with the exact test
(guard/evidence.py: SR gate, then COPY when p <= alpha), and writes ``alpha``, ``method``, ``assumption``,
``queries_per_decision``, ``models[name, role, recipe, key_saw, sr, p_value, log10_p, queries, decision]`` and the
summary (``ks_p``, ``cp_upper``) with the machine record.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def main() -> int:
    from guardvla.experiments import evidence as E
    from guardvla.run.presets import get_preset

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="default")
    p.add_argument("--only", action="append", default=[], help="row name(s); default: every row")
    p.add_argument("--out", default=str(RESULTS / "evidence.json"))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    base = get_preset(args.preset)
    cfg = dataclasses.replace(base, name=f"{base.name}-evidence")
    rows = [r for r in E.ROWS if not args.only or r.name in args.only]
    if not rows:
        raise SystemExit(f"no row named {args.only} (rows: {[r.name for r in E.ROWS]})")
    command = "python benchmarks/evidence.py " + " ".join(sys.argv[1:])
    rec = E.run(cfg, Path(args.out), rows, command=command.strip(), progress=not args.no_progress,
                on_row=lambda m: print(f"{m['name']:24s} SR {m['sr']:.2f} log10 p {m['log10_p']:7.1f} "
                                       f"{m['decision']}", flush=True))
    print(E.table(rec))
    return 0


if __name__ == "__main__":
    sys.exit(main())
