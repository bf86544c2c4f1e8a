"""Behaviour-level watermark (paper Section 6.3, Appendix G; guardvla/guard/behavior.py), measured in rollouts.

    python benchmarks/behavior.py [--preset paper] [--set behavior.FIELD=VALUE ...]

On the demo's models (runs/<preset>, made by ``guardvla demo`` if missing; held-out models added in
runs/<preset>-behavior): P_t trained to make the watermarked model follow the verification motion under the
trigger, trigger-mode rollouts of every model scored by their distance to that motion, a threshold from the null
models' rollouts, and the plots. The study is guardvla.experiments.behavior. Writes benchmarks/results/behavior.json
and the figures (docs/img by default). Trained P_t and recorded paths are cached in the run folder.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
DOCS_IMG = Path(__file__).parent.parent / "docs" / "img"


def main() -> int:
    from guardvla.cli.common import resolve
    from guardvla.experiments import behavior as B

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   help="run override, or behavior.FIELD=VALUE for guard/behavior.py's BehaviorConfig")
    p.add_argument("--name", default=None)
    p.add_argument("--out", default=str(RESULTS / "behavior.json"))
    p.add_argument("--figures", default=str(DOCS_IMG), help="folder of the plots and GIFs (the docs' by default)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    bcfg = B.parse_behavior([o for o in args.overrides if o.startswith("behavior.")])
    args.overrides = [o for o in args.overrides if not o.startswith("behavior.")]
    B.run(resolve(args), Path(args.out), bcfg, Path(args.figures),
          command="python benchmarks/behavior.py " + " ".join(sys.argv[1:]), progress=not args.no_progress,
          log=lambda line: print(line, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
