"""Verification benchmark: every role of model, several detectors, thresholds calibrated on unseen null models.

    python benchmarks/verification.py [--preset paper] [--set KEY=VALUE ...]

The study is guardvla.experiments.verification. It trains (or reuses) the benchmark plan under runs/verification/models: the watermarked model, 3 clean, 3 noise and
2 decoy co-training negatives (a decoy carries an unrelated owner's fixed secret), 2 + 2 + 2 null models for
calibration (clean, noise, decoy), and held-out models never seen by co-training or calibration (2 clean, 1 noise,
1 decoy, another owner's watermarked model, the untouched starting model), plus the two
diagnostics (a second watermarked model with another seed, and a placebo clean model). Every model is run in
benign mode for SR (50 rollouts per task) with 10 trigger queries per rollout. Then each detector of DETECTORS
is co-trained, calibrated on the null models and applied to every model. Everything is cached, so a second run
only redoes what changed. Writes benchmarks/results/verification.json.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

RESULTS = Path(__file__).parent / "results"


def main() -> int:
    from guardvla.cli.common import add_run_args, resolve
    from guardvla.experiments import verification as V

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p, default_preset="paper")
    p.add_argument("--out", default=str(RESULTS / "verification.json"))
    p.add_argument("--detectors", default=",".join(V.DETECTORS), help="comma-separated labels of DETECTORS")
    args = p.parse_args()
    V.run(resolve(args), Path(args.out), [s for s in args.detectors.split(",") if s], args.overrides,
          command="python benchmarks/verification.py " + " ".join(sys.argv[1:]), progress=not args.no_progress,
          log=lambda line: print(line, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
