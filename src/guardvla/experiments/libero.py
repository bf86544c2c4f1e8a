"""The LIBERO study: SR and WIC of every model of the plan on LIBERO-Spatial, the whole GuardVLA job on LIBERO (the
libero extra; ``benchmarks/libero_demo.py`` runs it).

``run`` runs ``guardvla demo --env libero`` (the ``libero`` preset, docs/libero.md: expert demonstrations from
sampled placements, a base model pretrained on LIBERO-Object, safe fine-tuning of the plan's models, co-training,
calibration on the null models, verification from the fixed init states) and writes the report: ``models`` (per
model: ``name``, ``role``, ``sr``, ``wic``, ``decision``), the thresholds, and the minutes: ``calls`` holds each
call's wall-clock minutes (a stopped call too: SIGTERM and Ctrl-C record it) and ``minutes`` their sum. The demo
resumes (every stage is cached under runs/<name>), so a stopped run continues where it was.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

from guardvla.config import GuardVLAError
from guardvla.envs.libero.tasks import parse_task
from guardvla.experiments import model_rows
from guardvla.io import atomic_write_json
from guardvla.precision import machine_record
from guardvla.stages.demo import run_demo
from guardvla.stages.workflow import run_dir


def check(cfg) -> None:
    """Refuse a run that is not on LIBERO, or names a task LIBERO does not have, before anything runs."""
    if cfg.env.backend != "libero":
        raise GuardVLAError(f"env.backend is {cfg.env.backend!r}; this study is on LIBERO")
    for t in cfg.env.tasks:
        parse_task(t)


def run(cfg, out: Path, command: str = "", progress: bool = True) -> dict:
    check(cfg)
    report = json.loads(out.read_text()) if out.is_file() else {}
    held = (report.get("run"), report.get("tasks"), report.get("rollouts_per_task"))
    if report and held != (str(run_dir(cfg)), list(cfg.env.tasks), cfg.guard.verify.episodes_per_task):
        raise GuardVLAError(f"{out} holds another run (run, tasks, rollouts per task: {held}): name another --out")
    report.update(benchmark="libero", command=command, machine=machine_record(), run=str(run_dir(cfg)),
                  tasks=list(cfg.env.tasks), rollouts_per_task=cfg.guard.verify.episodes_per_task)
    calls = report.setdefault("calls", [])
    call = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "minutes": 0.0, "finished": False}
    calls.append(call)
    t0 = time.time()

    def stopped(signum, frame):  # SIGTERM (pkill) ends the call through the finally below
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stopped)
    try:
        demo = run_demo(cfg, progress=progress)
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
    return report


# --- tables -----------------------------------------------------------------------------------------------
def table(r: dict) -> str | None:
    """Per model of the LIBERO run: role, SR, WIC, decision; then the thresholds and the minutes it took."""
    if "models" not in r:
        return None
    lines = model_rows(r["models"])
    lines.append("")
    lines.append(f"{len(r['tasks'])} tasks ({', '.join(r['tasks'])}), {r['rollouts_per_task']} rollouts per task; "
                 f"tau_sr {r['tau_sr']:.3f}, tau_wic {r['tau_wic']:.4f}; {r['minutes']:.0f} min over "
                 f"{len(r['calls'])} call(s) on {r['machine']['cpu_count']} cores. `{r['command'].strip()}`")
    return "\n".join(lines)
