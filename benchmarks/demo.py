"""The README's main job, timed as a new user meets it: a fresh clone, the install, ``guardvla demo``, then quick.

    python benchmarks/demo.py [--workdir /tmp/guardvla-fresh] [--skip-quick] [--skip-tests]
                              [--out benchmarks/results/demo.json]

Clones the committed HEAD of this repository into ``--workdir`` (nothing of this checkout's .venv, runs or cache
goes along), runs the README's first command there (``bash scripts/install.sh`` and ``.venv/bin/guardvla demo``,
the default preset), then ``.venv/bin/guardvla demo --preset quick`` and the README's second command (the tests:
``bash scripts/install.sh --dev && .venv/bin/python -m pytest -q``), each timed by the wall clock, and writes
``preset``, ``imprint_method``, ``demo_minutes``, ``quick_minutes``, ``test_minutes`` (with pytest's closing
line), ``install_minutes``, every model's decision
(``models``, ``other_owner_key``, ``quick_models``), the thresholds, the commit and the machine record (``cpu``)
to ``--out``. A stopped run is continued with ``--resume`` (the clone and its caches are kept; the minutes are
then the demo's own summed stage minutes, ``resumed`` says so). ``--quick-only`` measures the quick preset again
in the kept clone, brought to this repository's HEAD (its run and dataset removed first), and replaces only the
quick fields of the report (``quick_commit`` names the commit they were measured at).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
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
        raise SystemExit(f"`{cmd}` failed with exit code {rc} (see {log})")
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


def quick_again(clone: Path, log: Path, out: Path) -> int:
    """The quick preset measured again from nothing in the kept clone at this repository's HEAD."""
    from guardvla.io import atomic_write_json
    from guardvla.presets import get_preset
    from guardvla.training.pipeline import dataset_dir

    if not (clone / ".git").is_dir() or not out.is_file():
        raise SystemExit(f"--quick-only needs the clone of an earlier run ({clone}) and its report ({out})")
    subprocess.run(["git", "-C", str(clone), "pull", "-q", "--ff-only"], check=True)
    cfg = get_preset("quick")
    shutil.rmtree(clone / "runs" / "quick", ignore_errors=True)
    shutil.rmtree(clone / dataset_dir(cfg, cfg.env, cfg.data), ignore_errors=True)
    timed("bash scripts/install.sh", clone, log)
    report = json.loads(out.read_text())
    report.update(measure_quick(clone, log), quick_commit=subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=clone, capture_output=True, text=True, check=True).stdout.strip())
    report["quick_command"] = "python benchmarks/demo.py " + " ".join(sys.argv[1:])
    atomic_write_json(out, report)
    print(f"quick {report['quick_minutes']:.1f} min -> {out}")
    return 0


def main() -> int:
    from guardvla.io import atomic_write_json
    from guardvla.precision import machine_record

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", default="/tmp/guardvla-fresh")
    p.add_argument("--resume", action="store_true", help="keep an existing clone and continue its runs")
    p.add_argument("--skip-quick", action="store_true")
    p.add_argument("--skip-tests", action="store_true")
    p.add_argument("--quick-only", action="store_true", help="measure quick again in the kept clone (see above)")
    p.add_argument("--out", default=str(RESULTS / "demo.json"))
    args = p.parse_args()

    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                            check=True).stdout.strip()
    clone = Path(args.workdir) / "guardvla"
    log = Path(args.workdir) / "demo.log"
    if args.quick_only:
        return quick_again(clone, log, Path(args.out))
    resumed = args.resume and clone.is_dir()
    if not resumed:
        shutil.rmtree(args.workdir, ignore_errors=True)
        Path(args.workdir).mkdir(parents=True)
        subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(clone)], check=True)
    install = timed("bash scripts/install.sh", clone, log)
    demo_wall = timed(MAIN, clone, log)
    demo = json.loads((clone / "runs" / "default" / "demo.json").read_text())
    config = json.loads((clone / "runs" / "default" / "config.json").read_text())
    report = {
        "benchmark": "demo", "command": "python benchmarks/demo.py " + " ".join(sys.argv[1:]),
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
    if not args.skip_quick:
        report.update(measure_quick(clone, log, resumed), quick_commit=report["commit"])
    if not args.skip_tests:
        report["test_command"] = TESTS
        report["test_minutes"] = timed(TESTS, clone, log)
        tail = [ln for ln in log.read_text().splitlines() if " passed" in ln]
        report["test_summary"] = tail[-1].strip() if tail else None
    atomic_write_json(Path(args.out), report)
    wrong = [m["name"] for m in report["models"] + report.get("quick_models", [])
             if (m["role"] == "watermarked") != (m["decision"] == "COPY")]
    print(f"demo {report['demo_minutes']:.1f} min, quick {report.get('quick_minutes', float('nan')):.1f} min on "
          f"{report['cpu']['cpu']}; {'every decision right' if not wrong else 'wrong: ' + ', '.join(wrong)}"
          f" -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
