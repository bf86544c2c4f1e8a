"""Benign benchmark of the embedded default: SR of the clean compact VLA and of the scripted expert.

    python benchmarks/benign.py [--preset default] [--set KEY=VALUE ...]

Runs ``guardvla benign`` (demos -> base model -> clean fine-tune -> rollouts; every stage cached or resumed)
and writes benchmarks/results/benign.json with the machine it ran on.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

RESULTS = Path(__file__).parent / "results"


def main() -> int:
    from guardvla.precision import machine_record


    from guardvla.cli.common import add_run_args, resolve
    from guardvla.io import atomic_write_json
    from guardvla.run.pipeline import run_benign

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p)
    p.add_argument("--out", default=str(RESULTS / "benign.json"))
    args = p.parse_args()
    cfg = resolve(args)
    t0 = time.time()
    report = run_benign(cfg, progress=not args.no_progress)
    report = {
        "benchmark": "benign",
        "command": "python benchmarks/benign.py " + " ".join(sys.argv[1:]),
        **report,
        "total_minutes_this_run": (time.time() - t0) / 60,
        "machine": machine_record(),
        "config": cfg.to_dict(),
    }
    atomic_write_json(Path(args.out), report)
    print(json.dumps({k: report[k] for k in ("sr_clean", "sr_expert", "rollouts_per_task", "train_minutes")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
