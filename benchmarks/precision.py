"""Steps per second of an oft-compact training step and of a trigger-query batch, per precision and option.

    python benchmarks/precision.py [--steps 6] [--compile] [--out benchmarks/results/precision.json]

The study is guardvla.experiments.precision (its docstring lists the rows). Writes --out with the machine record.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def main() -> int:
    from guardvla.experiments import precision as P
    from guardvla.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=6, help="timed steps per block (3 blocks, after 2 warm-up steps)")
    p.add_argument("--compile", action="store_true", help="also time torch.compile (minutes of compiling)")
    p.add_argument("--out", default=str(RESULTS / "precision.json"))
    args = p.parse_args()
    report = P.run(args.steps, args.compile, "python benchmarks/precision.py " + " ".join(sys.argv[1:]),
                   log=lambda line: print(line, flush=True))
    atomic_write_json(Path(args.out), report)
    m = report["machine"]
    print(f"auto chose {report['auto']} on {m['cpu']} ({m['cpu_capability']}, native bf16 {m['native_bf16']}) "
          f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
