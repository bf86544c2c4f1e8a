"""The removal frontier: each attack family swept in strength, the released model and an innocent control
verified at every point (SR, exact p-value, WIC, decision); writes benchmarks/results/frontier.json, its tables in
docs/robustness.md and the figure docs/img/frontier.png. With --multi-key, releases that carry K keys each
(experiments/multikey.py) and, with --one-key, attacks on the K >= 3 release by the holder of one key. Resumable:
points already measured are kept.

    python benchmarks/frontier.py [--preset default] [--families prune,noise,...] [--seeds 1]
    python benchmarks/frontier.py --families none --multi-key 1,3,5 --one-key adaptive,invariance [--budget per-key]
        [--key-carriers warp,stegastamp]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from guardvla.config import GuardVLAError, apply_overrides
from guardvla.experiments import frontier, multikey
from guardvla.run.presets import get_preset

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--families", default=",".join(frontier.SWEEPS),
                    help=f"comma-separated, of {', '.join(frontier.SWEEPS)} ('none': only what is held)")
    ap.add_argument("--multi-key", default="", help="comma-separated numbers of keys per release, e.g. 1,3,5")
    ap.add_argument("--one-key", default="", help=f"attacks by the holder of one key, of {', '.join(multikey.ONE_KEY_ATTACKS)}")
    ap.add_argument("--cross", type=float, default=None,
                    help="the K-key releases' guard.imprint.cross_fraction (default: the preset's)")
    ap.add_argument("--budget", default="fixed", choices=multikey.BUDGETS,
                    help="the K-key runs' training: the preset's steps, or K times them (per-key)")
    ap.add_argument("--key-carriers", default="", help="the carriers of keys 2..K in turn, e.g. warp,stegastamp "
                    "(default: every key on the preset's carrier)")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "frontier.json"))
    ap.add_argument("--figure", default=str(ROOT / "docs" / "img" / "frontier.png"))
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    ks = [k for k in args.multi_key.split(",") if k]
    if not all(k.isdigit() for k in ks):
        print(f"frontier.py: --multi-key takes numbers of keys, e.g. 1,3,5 (got {args.multi_key!r})", file=sys.stderr)
        return 2
    ks = [int(k) for k in ks]
    try:
        cfg = apply_overrides(get_preset(args.preset), args.overrides)
        command = "python benchmarks/frontier.py " + " ".join(sys.argv[1:])
        families = [f for f in args.families.split(",") if f and f != "none"]
        report = frontier.run(cfg, Path(args.out), families, args.seeds, command.strip(), progress=not args.no_progress)
        if args.multi_key or args.one_key:
            report = multikey.run(cfg, Path(args.out), ks, [a for a in args.one_key.split(",") if a],
                                  command.strip(), progress=not args.no_progress, cross=args.cross,
                                  budget=args.budget, carriers=[c for c in args.key_carriers.split(",") if c])
    except GuardVLAError as e:
        print(f"frontier.py: {e}", file=sys.stderr)
        return 2
    frontier.plot(report, Path(args.figure))
    print(frontier.summary_table(report))
    if report.get("multi_key"):
        print(multikey.table(report) + "\n\n" + multikey.one_key_table(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
