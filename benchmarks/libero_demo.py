"""SR and WIC of every model of the plan on LIBERO-Spatial: the whole GuardVLA job on LIBERO (the libero extra).

    python benchmarks/libero_demo.py [--tasks spatial-0,spatial-1,..] [--trials 10] [--set FIELD=VALUE ...] [--out FILE]

The study is guardvla.experiments.libero (resumable; a stopped call is recorded). Writes
benchmarks/results/libero.json. (Not named libero.py: the name would hide the libero package when the script runs.)
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def main() -> int:
    from guardvla.cli.common import add_env_args, add_run_args, resolve
    from guardvla.config import ConfigError, GuardVLAError
    from guardvla.experiments import libero as L

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p)
    add_env_args(p)
    p.add_argument("--out", default=str(RESULTS / "libero.json"))
    args = p.parse_args()
    if args.preset is None and args.env is None:
        args.env = "libero"
    if args.trials is not None and args.trials < 1:
        raise SystemExit("--trials must be >= 1")
    try:
        report = L.run(resolve(args), Path(args.out), "python benchmarks/libero_demo.py " + " ".join(sys.argv[1:]),
                       progress=not args.no_progress)
    except (ConfigError, GuardVLAError) as e:
        raise SystemExit(str(e)) from None
    for m in report["models"]:
        print(f"{m['name']:24s} {m['role']:20s} SR {m['sr']:.2f} WIC {m['wic']:.4f} {m['decision']}", flush=True)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
