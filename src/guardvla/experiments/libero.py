"""The LIBERO study: SR and evidence of every model of the plan on LIBERO suites, the whole GuardVLA job on LIBERO
(the libero extra; ``benchmarks/libero_demo.py`` runs it).

``run`` runs ``guardvla demo`` on one suite's tasks (the ``libero`` preset: the paper's recipe on all of Spatial;
``libero-default``: the default method on a CPU cut of a suite, docs/libero.md) and files its report in the results
file under ``runs[<run name>]``, so that one file holds every suite: ``suite``, ``preset``, ``family``, ``tasks``,
``rollouts_per_task``, ``models`` (per model: ``name``, ``role``, ``sr``, ``wic``, ``decision``, and ``p_value``,
``log10_p`` where the exact test decides), the thresholds and decision rule, ``stage_minutes`` (the demo's own,
summed over every call that ran a stage) and ``calls`` (each benchmark call's wall-clock minutes, a stopped one too:
SIGTERM and Ctrl-C record it). The demo resumes (every stage is cached under runs/<name>), so a stopped run
continues where it was. A file of the older one-run layout is moved under its run's name on the first write.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

from guardvla.config import GuardVLAError
from guardvla.envs.libero.tasks import SUITES, parse_task
from guardvla.experiments import model_rows
from guardvla.io import atomic_write_json
from guardvla.precision import machine_record
from guardvla.stages.demo import run_demo
from guardvla.stages.method import run_dir

SUITE_TITLES = {"spatial": "LIBERO-Spatial", "object": "LIBERO-Object", "goal": "LIBERO-Goal", "10": "LIBERO-10"}


def suite_of(tasks) -> str:
    """The one suite all the tasks belong to (a run mixes none)."""
    suites = sorted({parse_task(t).suite for t in tasks})
    if len(suites) != 1:
        raise GuardVLAError(f"env.tasks span the suites {', '.join(suites)}: a LIBERO study run is on one suite")
    return suites[0]


def check(cfg) -> None:
    """Refuse a run that is not on LIBERO, names a task LIBERO does not have, or mixes suites, before anything runs."""
    if cfg.env.backend != "libero":
        raise GuardVLAError(f"env.backend is {cfg.env.backend!r}; this study is on LIBERO")
    suite_of(cfg.env.tasks)


def load(out: Path) -> dict:
    """The results file in the layout of several runs (an older one-run file moved under its run's name)."""
    old = json.loads(out.read_text()) if out.is_file() else {}
    return {"benchmark": "libero", "command": old.get("command", ""), "machine": old.get("machine", {}),
            "runs": load_runs(old)}


def run(cfg, out: Path, command: str = "", progress: bool = True, preset: str = "") -> dict:
    """Run (or resume) the demo of ``cfg`` and file it in ``out``; returns that run's record."""
    check(cfg)
    report = load(out)
    name = run_dir(cfg).name
    rec = report["runs"].setdefault(name, {})
    held = (rec.get("run"), rec.get("tasks"), rec.get("rollouts_per_task"))
    if rec and held != (str(run_dir(cfg)), list(cfg.env.tasks), cfg.guard.verify.episodes_per_task):
        raise GuardVLAError(f"{out} holds another run named {name} (run, tasks, rollouts per task: {held}): "
                            f"name another --out or --name")
    report.update(command=command, machine=machine_record())  # the last call's; each run keeps its own
    rec.update(command=command, machine=machine_record(), run=str(run_dir(cfg)), suite=suite_of(cfg.env.tasks),
               preset=preset or rec.get("preset") or cfg.name, family=cfg.model.family, tasks=list(cfg.env.tasks),
               rollouts_per_task=cfg.guard.verify.episodes_per_task)
    calls = rec.setdefault("calls", [])
    call = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "minutes": 0.0, "finished": False}
    calls.append(call)
    t0 = time.time()

    def stopped(signum, frame):  # SIGTERM (pkill) ends the call through the finally below
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stopped)
    try:
        demo = run_demo(cfg, progress=progress)
        keep = ("name", "role", "sr", "wic", "wic_decision", "decision", "p_value", "log10_p")
        rec.update(models=[{k: m[k] for k in keep if k in m} for m in demo["models"]],
                   tau_sr=demo["tau_sr"], tau_wic=demo["tau_wic"], decision_rule=demo["decision_rule"],
                   alpha=demo["alpha"], imprint_method=demo["imprint_method"], stage_minutes=demo["timings"])
        call["finished"] = True
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not stop the write
        call["minutes"] = (time.time() - t0) / 60
        rec["minutes"] = sum(c["minutes"] for c in calls)
        atomic_write_json(out, report)
        signal.signal(signal.SIGTERM, previous)
    return rec


def load_runs(r: dict) -> dict[str, dict]:
    """The runs of a libero.json in either layout (the one-run layout: the paper recipe on LIBERO-Spatial)."""
    if "models" in r:
        return {Path(r["run"]).name: dict(r, suite=suite_of(r["tasks"]), preset=Path(r["run"]).name)}
    return r.get("runs", {})


# --- tables -----------------------------------------------------------------------------------------------
def sorted_runs(r: dict) -> list[tuple[str, dict]]:
    """(name, record) of the finished runs of a libero.json, in the suites' order, the paper recipe first."""
    runs = [(name, run) for name, run in load_runs(r).items() if "models" in run]
    return sorted(runs, key=lambda x: (list(SUITES).index(x[1]["suite"]), x[1].get("preset") != "libero", x[0]))


def table(r: dict) -> str | None:
    """Per run (suite and preset): each model's role, SR, evidence, decision; then its thresholds and minutes."""
    lines: list[str] = []
    for name, run_ in sorted_runs(r):
        minutes = run_.get("stage_minutes", {}).get("total_minutes", run_["minutes"])
        lines += [f"**{SUITE_TITLES[run_['suite']]}, preset `{run_['preset']}`, {run_.get('family', 'oft-compact')}** "
                  f"(run `{name}`)", ""]
        lines += model_rows(run_["models"])
        lines += ["", f"{len(run_['tasks'])} tasks ({', '.join(run_['tasks'])}), {run_['rollouts_per_task']} "
                      f"rollouts per task; {run_.get('decision_rule', 'WIC >= tau_wic')}; tau_sr "
                      f"{run_['tau_sr']:.3f}, tau_wic {run_['tau_wic']:.4f}; {minutes:.0f} min on "
                      f"{run_['machine']['cpu_count']} cores. `{run_['command'].strip()}`", ""]
    return "\n".join(lines).rstrip() or None
