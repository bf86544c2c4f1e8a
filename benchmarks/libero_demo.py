"""SR and evidence of every model of the plan on a LIBERO suite: the whole GuardVLA job on LIBERO (the libero extra).

    python benchmarks/libero_demo.py [--preset libero-default --suite object] [--tasks spatial-0,..] [--trials 10]
                                     [--set FIELD=VALUE ...] [--out FILE]

The study is guardvla.experiments.libero (resumable; a stopped call is recorded). ``--suite S`` runs the preset's
number of tasks from suite S's tasks that have scripted demonstrations, as the run ``<preset>-<S>``. Each run is
filed under its name in benchmarks/results/libero.json. (Not named libero.py: the name would hide the libero
package when the script runs.)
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
    from guardvla.envs.libero.tasks import expert_tasks
    from guardvla.experiments import libero as L
    from guardvla.run.presets import ENV_PRESETS, get_preset

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p)
    add_env_args(p)
    p.add_argument("--out", default=str(RESULTS / "libero.json"))
    p.add_argument("--suite", default=None, help="a LIBERO suite (spatial, object, goal) instead of --tasks")
    args = p.parse_args()
    if args.preset is None and args.env is None:
        args.env = "libero"
    if args.trials is not None and args.trials < 1:
        raise SystemExit("--trials must be >= 1")
    if args.suite is not None and args.tasks:
        raise SystemExit("--suite and --tasks both name the tasks: give one")
    preset = args.preset or ENV_PRESETS[args.env]
    try:
        if args.suite is not None:
            args.tasks = ",".join(expert_tasks(args.suite)[:len(get_preset(preset).env.tasks)])
            if not args.tasks:
                raise SystemExit(f"--suite {args.suite}: no task of it has scripted demonstrations yet")
            args.name = args.name or f"{preset}-{args.suite}"
        run = L.run(resolve(args), Path(args.out), "python benchmarks/libero_demo.py " + " ".join(sys.argv[1:]),
                    progress=not args.no_progress, preset=preset)
    except (ConfigError, GuardVLAError) as e:
        raise SystemExit(str(e)) from None
    for m in run["models"]:
        evidence = f"p {m['p_value']:.2g}" if m.get("p_value") is not None else f"WIC {m['wic']:.4f}"
        print(f"{m['name']:24s} {m['role']:20s} SR {m['sr']:.2f} {evidence} {m['decision']}", flush=True)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
