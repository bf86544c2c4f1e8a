"""Sensitivity (the paper's Appendix E, Figure 6): WIC against lambda, the triplet margin and the message length.

    python benchmarks/sensitivity.py [--preset paper] [--lam 0.5,1,2,4,8,12,16] [--lam-cls 0.5,1,2,4,8,12,16]
                                     [--margin 0.1,0.25,0.5,1,2] [--message-bits 4,6,8,12] [--seeds 0,1,2]
    python benchmarks/sensitivity.py --replot     (the summary and the plot again from the results file)

The study is guardvla.experiments.sensitivity (its docstring says what each run is). Writes
benchmarks/results/sensitivity.json (resumable) and docs/img/sensitivity.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PLOT = ROOT / "docs" / "img" / "sensitivity.png"


def main() -> int:
    from guardvla.cli.common import resolve
    from guardvla.experiments import sensitivity as S
    from guardvla.stages.study import add_study_args

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_study_args(p, RESULTS / "sensitivity.json")
    p.add_argument("--lam", default="0.5,1,2,4,8,12,16", help="lambda on the triplet loss (Eq. 9)")
    p.add_argument("--lam-cls", default="0.5,1,2,4,8,12,16", help="lambda on the classification loss (the appendix)")
    p.add_argument("--margin", default="0.1,0.25,0.5,1,2")
    p.add_argument("--message-bits", default="4,6,8,12")
    p.add_argument("--plot", default=str(PLOT))
    p.add_argument("--replot", action="store_true",
                   help="summarize the runs of the results file again, redraw the plot and stop (no training)")
    args = p.parse_args()
    if args.replot:
        S.finish(json.loads(Path(args.out).read_text()), Path(args.out), Path(args.plot))
        return 0
    sweeps = {name: [float(v) for v in values.split(",") if v]
              for name, values in (("lam", args.lam), ("lam_cls", args.lam_cls), ("margin", args.margin),
                                   ("message_bits", args.message_bits))}
    S.run(resolve(args), Path(args.out), sweeps, [int(s) for s in args.seeds.split(",")], sys.argv[1:],
          Path(args.plot), progress=not args.no_progress, log=lambda line: print(line, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
