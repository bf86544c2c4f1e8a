"""The paper's Table 7: the warp carrier on the OFT-style compact model, the main job run with it.

    python benchmarks/warp_oft.py [--preset paper] [--carrier warp]

The study is guardvla.experiments.warp_oft (resumable: every stage of the main job is reused when there). Writes
every model's SR, WIC and decision, the thresholds, the minutes and the machine to
benchmarks/results/warp_oft.json; docs/paper.md shows it beside the paper's Table 7.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    from guardvla.config import GuardVLAError, apply_overrides
    from guardvla.experiments import warp_oft as W
    from guardvla.io import atomic_write_json
    from guardvla.run.presets import get_preset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--carrier", default="warp")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "warp_oft.json"))
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    try:
        cfg = apply_overrides(get_preset(args.preset), args.overrides)
        rec = W.run(cfg, args.carrier, progress=not args.no_progress,
                    command=" ".join(["python benchmarks/warp_oft.py", *sys.argv[1:]]))
    except GuardVLAError as e:
        print(f"warp_oft.py: {e}", file=sys.stderr)
        return 2
    atomic_write_json(Path(args.out), rec)
    print(W.table(rec))
    return 0


if __name__ == "__main__":
    sys.exit(main())
