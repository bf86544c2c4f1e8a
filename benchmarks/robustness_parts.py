"""Where a fine-tuning attack's WIC goes: the attacked models of robustness.json with one part put back.

    python benchmarks/robustness_parts.py [--preset paper] [--rows finetune-lora,...]

The study is guardvla.experiments.robustness_parts (scoring only). Writes benchmarks/results/robustness_parts.json.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def main() -> int:
    from guardvla.cli.common import add_run_args, resolve
    from guardvla.config import GuardVLAError
    from guardvla.experiments import robustness_parts as R

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p, default_preset="paper")
    p.add_argument("--rows", default=",".join(R.DEFAULT_ROWS))
    p.add_argument("--source", default=str(RESULTS / "robustness.json"))
    p.add_argument("--out", default=str(RESULTS / "robustness_parts.json"))
    args = p.parse_args()
    try:
        R.run(resolve(args), Path(args.source), Path(args.out), [r for r in args.rows.split(",") if r],
              command="python benchmarks/robustness_parts.py " + " ".join(sys.argv[1:]),
              log=lambda line: print(line, flush=True))
    except GuardVLAError as e:
        raise SystemExit(str(e)) from None
    return 0


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    sys.exit(main())
