"""The removal frontier: each attack family swept in strength, the released model and an innocent control
verified at every point (SR, exact p-value, WIC, decision); writes benchmarks/results/frontier.json, its tables in
docs/robustness.md and the figure docs/img/frontier.png. Resumable: points already measured are kept.

    python benchmarks/frontier.py [--preset default] [--families prune,noise,...] [--seeds 1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from guardvla.config import GuardVLAError, apply_overrides
from guardvla.experiments import frontier
from guardvla.run.presets import get_preset

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--families", default=",".join(frontier.SWEEPS),
                    help=f"comma-separated, of {', '.join(frontier.SWEEPS)}")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "frontier.json"))
    ap.add_argument("--figure", default=str(ROOT / "docs" / "img" / "frontier.png"))
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    try:
        cfg = apply_overrides(get_preset(args.preset), args.overrides)
        command = "python benchmarks/frontier.py " + " ".join(sys.argv[1:])
        report = frontier.run(cfg, Path(args.out), [f for f in args.families.split(",") if f], args.seeds,
                              command.strip(), progress=not args.no_progress)
    except GuardVLAError as e:
        print(f"frontier.py: {e}", file=sys.stderr)
        return 2
    frontier.plot(report, Path(args.figure))
    print(frontier.summary_table(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
