"""SR and WIC of the clean, watermarked and noise models of every compact family on the embedded default.

    python benchmarks/families.py [--families oft-compact,adapter-compact,pi-compact] [--set FIELD=VALUE ...]

The study is guardvla.experiments.families. Writes benchmarks/results/families.json after every family.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def main() -> int:
    from guardvla.experiments import families as F

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--families", default=",".join(F.PRESET))
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--smoke", action="store_true",
                   help="path check: the smoke preset with each family's model (tiny, seconds; not a result)")
    p.add_argument("--out", default=str(RESULTS / "families.json"))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    F.run(args.families.split(","), Path(args.out), args.overrides, args.smoke,
          command="python benchmarks/families.py " + " ".join(sys.argv[1:]), progress=not args.no_progress,
          log=lambda line: print(line, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
