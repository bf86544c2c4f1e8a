"""Train the learned stegastamp carrier on the preset's demonstration frames and record its held-out fidelity and
bit accuracy (clean and after JPEG q75) against the rule for shipping weights: writes
benchmarks/results/stegastamp_train.json (the weights go to --weights, under cache/ by default).

    python benchmarks/stegastamp_train.py [--preset default] [--steps 8000] [--max-minutes 18]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from guardvla.carriers.stegastamp.train import train_stegastamp
from guardvla.config import GuardVLAError, apply_overrides
from guardvla.io import atomic_write_json
from guardvla.precision import machine_record
from guardvla.run.pipeline import ensure_dataset
from guardvla.run.presets import get_preset

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--max-minutes", type=float, default=18.0)
    ap.add_argument("--bits", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weights", default=None, help="folder for the weights (default: <cache>/stegastamp/<preset>)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "stegastamp_train.json"))
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    try:
        cfg = apply_overrides(get_preset(args.preset), args.overrides)
        dataset = ensure_dataset(cfg, progress=not args.no_progress)
        weights = Path(args.weights) if args.weights else Path(cfg.cache_dir) / "stegastamp" / args.preset
        report = train_stegastamp(dataset, weights, bits=args.bits, steps=args.steps, max_minutes=args.max_minutes,
                                  seed=args.seed, progress=not args.no_progress)
    except GuardVLAError as e:
        print(f"stegastamp_train.py: {e}", file=sys.stderr)
        return 2
    record = {"benchmark": "stegastamp_train", "command": "python benchmarks/stegastamp_train.py "
              + " ".join(sys.argv[1:]), "machine": machine_record(), "weights": str(weights), **report}
    atomic_write_json(Path(args.out), record)
    print({k: record[k] for k in ("heldout_psnr_db", "heldout_bit_acc", "heldout_bit_acc_jpeg75", "shipped")})
    return 0


if __name__ == "__main__":
    sys.exit(main())
