"""The informed adversary's best keyless attempts, each beside an innocent control through the same attack:
function-equivalence attacks (permute, rotate, widen, each also followed by a fine-tune), input purification folded
into the weights (low-pass), and the invariance attack with the leaked, the paper's, a random and a generic secret;
verified with the aligned exact test. Writes benchmarks/results/adversary.json (rows of other families and calls
kept), with ``unattacked`` (raw and aligned p of the released model) and ``alignment_null`` (an innocent model's
p under freshly drawn imprint keys: uniform when the aligned test is exact).

    python benchmarks/adversary.py [--preset default] [--set KEY=VALUE ...] [--rows permute,widen,...]
        [--null-keys 200]
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from guardvla.config import apply_overrides
from guardvla.experiments import adversary
from guardvla.run.presets import get_preset

RESULTS = Path(__file__).parent / "results"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="default")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--rows", default="", help=f"comma-separated, of {', '.join(adversary.ROWS)} (default: all that "
                   "the preset's backbone admits)")
    p.add_argument("--null-keys", type=int, default=adversary.NULL_KEYS)
    p.add_argument("--out", default=str(RESULTS / "adversary.json"))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    rows = [r for r in args.rows.split(",") if r]
    unknown = [r for r in rows if r not in adversary.ROWS]
    if unknown:
        raise SystemExit(f"unknown row(s) {unknown} (rows: {', '.join(adversary.ROWS)})")
    cfg = apply_overrides(get_preset(args.preset), args.overrides)
    command = "python benchmarks/adversary.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    rec = adversary.run(cfg, Path(args.out), rows or None, args.null_keys, command=command.strip(),
                        progress=not args.no_progress)
    print(adversary.table(rec))
    return 0


if __name__ == "__main__":
    sys.exit(main())
