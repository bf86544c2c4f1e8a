"""SR and WIC of every model of the plan on LIBERO-Spatial: the whole GuardVLA job on LIBERO (the libero extra).

    python benchmarks/libero_demo.py [--tasks spatial-0,spatial-1,..] [--trials 10] [--set FIELD=VALUE ...] [--out FILE]

Runs ``guardvla demo --env libero`` (the ``libero`` preset, docs/libero.md: expert demonstrations from sampled
placements, a base model pretrained on LIBERO-Object, safe fine-tuning of the plan's models, co-training,
calibration on the null models, verification from the fixed init states) with the tasks and trials given, and
writes benchmarks/results/libero.json: ``models`` (per model: ``name``, ``role``, ``sr``, ``wic``,
``decision``), the thresholds, and the minutes: ``calls`` holds each call's wall-clock minutes (a stopped call
too: SIGTERM and Ctrl-C record it) and ``minutes`` their sum. The demo resumes (every stage is cached under
runs/<name>), so a stopped run continues where it was. (Not named libero.py: a script's folder comes first on
sys.path, and that name would hide the libero package.)
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def main() -> int:
    from guardvla.precision import machine_record

    import json

    from guardvla.cli.common import add_env_args, add_run_args, resolve
    from guardvla.config import ConfigError
    from guardvla.envs.libero.tasks import parse_task
    from guardvla.guard.demo import run_demo
    from guardvla.guard.workflow import run_dir
    from guardvla.io import atomic_write_json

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
        cfg = resolve(args)
        for t in cfg.env.tasks if cfg.env.backend == "libero" else ():
            parse_task(t)  # a task LIBERO does not have: refused before anything runs
    except ConfigError as e:
        raise SystemExit(str(e)) from None
    if cfg.env.backend != "libero":
        raise SystemExit(f"--preset {args.preset}: env.backend is {cfg.env.backend!r}; this benchmark is on LIBERO")
    out = Path(args.out)
    report = json.loads(out.read_text()) if out.is_file() else {}
    held = (report.get("run"), report.get("tasks"), report.get("rollouts_per_task"))
    if report and held != (str(run_dir(cfg)), list(cfg.env.tasks), cfg.guard.verify.episodes_per_task):
        raise SystemExit(f"{out} holds another run (run, tasks, rollouts per task: {held}): name another --out")
    report.update(benchmark="libero", command="python benchmarks/libero_demo.py " + " ".join(sys.argv[1:]),
                  machine=machine_record(), run=str(run_dir(cfg)), tasks=list(cfg.env.tasks),
                  rollouts_per_task=cfg.guard.verify.episodes_per_task)
    calls = report.setdefault("calls", [])
    call = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "minutes": 0.0, "finished": False}
    calls.append(call)
    t0 = time.time()

    def stopped(signum, frame):  # SIGTERM (pkill) ends the call through the finally below
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stopped)
    try:
        demo = run_demo(cfg, progress=not args.no_progress)
        report.update(models=[{"name": m["name"], "role": m["role"], "sr": m["sr"], "wic": m["wic"],
                               "decision": m["decision"]} for m in demo["models"]],
                      tau_sr=demo["tau_sr"], tau_wic=demo["tau_wic"], timings_last_call=demo["timings"])
        call["finished"] = True
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not stop the write
        call["minutes"] = (time.time() - t0) / 60
        report["minutes"] = sum(c["minutes"] for c in calls)
        atomic_write_json(out, report)
        signal.signal(signal.SIGTERM, previous)
    for m in report["models"]:
        print(f"{m['name']:24s} {m['role']:20s} SR {m['sr']:.2f} WIC {m['wic']:.4f} {m['decision']}", flush=True)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
