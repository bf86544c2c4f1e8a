"""The README's main job, timed as a new user meets it: a fresh clone, the install, ``guardvla demo``, then quick
(``benchmarks/demo.py`` runs it).

``run`` clones the committed HEAD of a repository (nothing of the checkout's .venv, runs or cache goes along),
runs the README's first command there (``bash scripts/install.sh`` and ``.venv/bin/guardvla demo``, the default
preset), then ``.venv/bin/guardvla demo --preset quick`` and the README's second command (the tests), each timed
by the wall clock, and writes ``preset``, ``imprint_method``, ``demo_minutes``, ``quick_minutes``,
``test_minutes`` (with pytest's closing line), ``install_minutes``, every model's decision (``models``,
``other_owner_key``, ``quick_models``), the thresholds, the commit and the machine record (``cpu``). With
``resume`` the clone and its caches are kept (the minutes are then the demo's own summed stage minutes,
``resumed`` says so). ``quick_again`` measures the quick preset again in the kept clone, brought to HEAD (its run
and dataset removed first), and replaces only the quick fields of the report.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

from guardvla.config import GuardVLAError
from guardvla.experiments import model_rows
from guardvla.io import atomic_write_json
from guardvla.precision import machine_record
from guardvla.run.pipeline import dataset_dir
from guardvla.run.presets import get_preset

MAIN = ".venv/bin/guardvla demo --no-progress"
QUICK = ".venv/bin/guardvla demo --preset quick --no-progress"
TESTS = "bash scripts/install.sh --dev && .venv/bin/python -m pytest -q"


def timed(cmd: str, cwd: Path, log: Path) -> float:
    """Minutes the shell command took; its output goes to ``log``; a failure stops the benchmark."""
    t = time.time()
    with log.open("a") as f:
        f.write(f"$ {cmd}\n")
        f.flush()
        rc = subprocess.run(["bash", "-c", cmd], cwd=cwd, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        raise GuardVLAError(f"`{cmd}` failed with exit code {rc} (see {log})")
    return (time.time() - t) / 60


def rows(demo: dict, key: str = "models") -> list[dict]:
    return [{k: m.get(k) for k in ("name", "role", "sr", "p_value", "log10_p", "wic", "wic_decision", "decision",
                                   "queries")} for m in demo[key]]


def measure_quick(clone: Path, log: Path, resumed: bool = False) -> dict:
    wall = timed(QUICK, clone, log)
    quick = json.loads((clone / "runs" / "quick" / "demo.json").read_text())
    return {"quick_minutes": quick["timings"]["total_minutes"] if resumed else wall,
            "quick_stage_minutes": quick["timings"], "quick_models": rows(quick),
            "quick_other_owner_key": rows(quick, "other_owner_key"), "quick_tau_sr": quick["tau_sr"],
            "quick_tau_wic": quick["tau_wic"], "quick_alpha": quick.get("alpha"),
            "quick_decision_rule": quick.get("decision_rule")}


def quick_again(clone: Path, log: Path, out: Path, command: str = "") -> dict:
    """The quick preset measured again from nothing in the kept clone at this repository's HEAD."""
    if not (clone / ".git").is_dir() or not out.is_file():
        raise GuardVLAError(f"--quick-only needs the clone of an earlier run ({clone}) and its report ({out})")
    subprocess.run(["git", "-C", str(clone), "pull", "-q", "--ff-only"], check=True)
    cfg = get_preset("quick")
    shutil.rmtree(clone / "runs" / "quick", ignore_errors=True)
    shutil.rmtree(clone / dataset_dir(cfg, cfg.env, cfg.data), ignore_errors=True)
    timed("bash scripts/install.sh", clone, log)
    report = json.loads(out.read_text())
    report.update(measure_quick(clone, log), quick_commit=subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=clone, capture_output=True, text=True, check=True).stdout.strip())
    report["quick_command"] = command
    atomic_write_json(out, report)
    return report


def run(root: Path, workdir: Path, out: Path, resume: bool = False, skip_quick: bool = False,
        skip_tests: bool = False, command: str = "") -> dict:
    """Clone ``root``'s HEAD into ``workdir`` and time the README's commands there (see the module docstring)."""
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                            check=True).stdout.strip()
    clone = workdir / "guardvla"
    log = workdir / "demo.log"
    resumed = resume and clone.is_dir()
    if not resumed:
        shutil.rmtree(workdir, ignore_errors=True)
        workdir.mkdir(parents=True)
        subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(root), str(clone)], check=True)
    install = timed("bash scripts/install.sh", clone, log)
    demo_wall = timed(MAIN, clone, log)
    demo = json.loads((clone / "runs" / "default" / "demo.json").read_text())
    config = json.loads((clone / "runs" / "default" / "config.json").read_text())
    report = {
        "benchmark": "demo", "command": command,
        "readme_command": "bash scripts/install.sh && " + MAIN.replace(" --no-progress", ""),
        "commit": subprocess.run(["git", "rev-parse", "HEAD"], cwd=clone, capture_output=True, text=True,
                                 check=True).stdout.strip(),
        "source_commit": commit, "resumed": resumed,
        "preset": demo["preset"], "imprint_method": config["guard"]["imprint"]["method"],
        "install_minutes": install,
        "demo_minutes": demo["timings"]["total_minutes"] if resumed else demo_wall,
        "demo_stage_minutes": demo["timings"],
        "models": rows(demo), "other_owner_key": rows(demo, "other_owner_key"),
        "tau_sr": demo["tau_sr"], "tau_wic": demo["tau_wic"], "null_models": demo["null_models"],
        "alpha": demo.get("alpha"), "decision_rule": demo.get("decision_rule"),
        "rollouts_per_task": demo["rollouts_per_task"],
        "cpu": machine_record(),
    }
    if not skip_quick:
        report.update(measure_quick(clone, log, resumed), quick_commit=report["commit"])
    if not skip_tests:
        report["test_command"] = TESTS
        report["test_minutes"] = timed(TESTS, clone, log)
        tail = [ln for ln in log.read_text().splitlines() if " passed" in ln]
        report["test_summary"] = tail[-1].strip() if tail else None
    atomic_write_json(out, report)
    return report


# --- tables -----------------------------------------------------------------------------------------------
def table(r: dict) -> str | None:
    """The README's main job and quick from a fresh clone: per model, SR, WIC and decision; then the minutes."""
    if "models" not in r:
        return None
    lines = model_rows(r["models"], r.get("other_owner_key", []))
    cpu = r["cpu"]
    lines.append("")
    rule = f"COPY when the exact p-value is at most {r['alpha']:g}; " if r.get("alpha") else ""
    lines.append(f"Preset `{r['preset']}` (imprint `{r['imprint_method']}`), {rule}{r['rollouts_per_task']} rollouts per task; "
                 f"tau_sr {r['tau_sr']:.3f}, tau_wic {r['tau_wic']:.4f} "
                 + (f"(from {', '.join(r['null_models'])}). " if r["null_models"] else "(H_c's own boundary). ")
                 + f"From a fresh clone on {cpu['cpu']} ({cpu['cpu_capability']}, native bf16 "
                 f"{'yes' if cpu['native_bf16'] else 'no'}, precision auto: {cpu['auto_precision']}), "
                 f"{cpu['cpu_count']} cores: install {r['install_minutes']:.1f} min, the main job "
                 f"{r['demo_minutes']:.1f} min" + (f", quick {r['quick_minutes']:.1f} min" if "quick_minutes" in r else "")
                 + (f", the tests {r['test_minutes']:.1f} min ({r['test_summary']})" if "test_minutes" in r else "")
                 + f". `{r['command'].strip()}` at {r['commit'][:7]}"
                 + (f"; quick again at {r['quick_commit'][:7]}: `{r['quick_command'].strip()}`"
                    if r.get("quick_command") else ""))
    if "quick_models" in r:
        lines += [""] + model_rows(r["quick_models"], r.get("quick_other_owner_key", []), "quick: model")
    return "\n".join(lines)


def values(r: dict) -> dict[str, str]:
    """The numbers that prose quotes from demo.json (docs marked ``<!-- v:demo.NAME -->``)."""
    return {"main_minutes": f"{r['demo_minutes']:.0f}", "quick_minutes": f"{r['quick_minutes']:.0f}",
            "install_minutes": f"{r['install_minutes']:.0f}", "test_minutes": f"{r['test_minutes']:.0f}"}
