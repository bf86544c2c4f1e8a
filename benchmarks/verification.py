"""Verification benchmark: every role of model, several detectors, thresholds calibrated on unseen null models.

    python benchmarks/verification.py [--preset paper] [--set KEY=VALUE ...]

Trains (or reuses) the benchmark plan under runs/verification/models: the watermarked model, 3 clean, 3 noise and
2 decoy co-training negatives (a decoy carries an unrelated owner's fixed secret), 2 + 2 + 2 null models for
calibration (clean, noise, decoy), and held-out models never seen by co-training or calibration (2 clean, 1 noise,
1 decoy, another owner's watermarked model, the untouched starting model), plus the two
diagnostics (a second watermarked model with another seed, and a placebo clean model). Every model is run in
benign mode for SR (50 rollouts per task) with 10 trigger queries per rollout. Then each detector of DETECTORS
is co-trained, calibrated on the null models and applied to every model. Everything is cached, so a second run
only redoes what changed. Writes benchmarks/results/verification.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

RESULTS = Path(__file__).parent / "results"

from guardvla.experiments.verification import (COTRAIN_THIS_RUN, DEFAULT_DETECTOR, DETECTORS, PLAN,  # noqa: E402
                                               SCORED_THIS_RUN, ensure_key, evaluate_detector, paper_rule,
                                               summarize)
def main() -> int:

    from guardvla.cli.common import add_run_args, resolve
    from guardvla.config import apply_overrides
    from guardvla.guard.plan import model_plan
    from guardvla.guard.protect import protect, resolve_init
    from guardvla.guard.workflow import observed

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p, default_preset="paper")
    p.add_argument("--out", default=str(RESULTS / "verification.json"))
    p.add_argument("--detectors", default=",".join(DETECTORS), help="comma-separated labels of DETECTORS")
    args = p.parse_args()
    cfg = apply_overrides(resolve(args), PLAN + args.overrides)
    progress = not args.no_progress
    t0 = time.time()
    plan = model_plan(cfg.guard, cfg.seed)
    roles = {m.name: m.role for m in plan}
    names = [m.name for m in plan]
    protect(cfg, progress=progress)
    print(f"models ready after {(time.time() - t0) / 60:.1f} min", flush=True)
    init, _ = resolve_init(cfg, False)
    for n in names:
        o = observed(cfg, n, init)
        print(f"  {n:22s} SR {o.sr['sr']:.3f}", flush=True)
    print(f"benign runs ready after {(time.time() - t0) / 60:.1f} min", flush=True)
    detectors = {}
    t_score = time.time()
    for label in [s for s in args.detectors.split(",") if s]:
        dcfg, key = ensure_key(cfg, label, progress)
        positive = DETECTORS[label][0]
        rows = evaluate_detector(cfg, key, names, roles)
        th = key.thresholds
        detectors[label] = {"positive": positive, "negatives": DETECTORS[label][2], "cotrain": key.meta["cotrain"],
                            "cotrain_seconds": key.meta["cotrain_record"]["train_seconds"] + key.meta["cotrain_record"]["feature_seconds"],
                            "tau_wic": th["tau_wic"], "false_claim_bound": th["false_claim_bound"],
                            "dkw_epsilon": th["dkw_epsilon"], "n0": th["n0"], "null_wics": th["null_wic_by_model"],
                            "rows": rows, **summarize(rows, positive)}
        if label == DEFAULT_DETECTOR:
            pk = paper_rule(dcfg, key.path, label)
            prow = evaluate_detector(cfg, pk, names, roles)
            detectors[label]["paper_rule"] = {"tau_wic": pk.thresholds["tau_wic"], "warnings": pk.thresholds["warnings"],
                                              "rows": prow, **summarize(prow, positive)}
        print(f"[{label}] " + json.dumps({k: v for k, v in detectors[label].items() if k not in ("rows", "cotrain", "paper_rule", "null_wics")}), flush=True)
        write_report(args, cfg, detectors, names, roles, init, t0, t_score)
    return 0


def write_report(args, cfg, detectors, names, roles, init, t0, t_score) -> None:

    from guardvla.guard.workflow import observed
    from guardvla.io import atomic_write_json
    from guardvla.precision import machine_record

    main_rows = detectors[DEFAULT_DETECTOR]["rows"] if DEFAULT_DETECTOR in detectors else []
    sr = {r["name"]: r["sr"] for r in main_rows}
    demo = Path(cfg.output_dir) / "paper" / "demo.json"
    demo_minutes = json.loads(demo.read_text())["timings"]["total_minutes"] if demo.is_file() else None
    from guardvla.guard import thresholds as T

    th0 = detectors.get(DEFAULT_DETECTOR)
    n = cfg.guard.verify.episodes_per_task * len(cfg.env.tasks)
    key0 = None
    if th0:
        from guardvla.guard.key import load_key

        key0 = load_key(Path(cfg.output_dir) / cfg.name / "keys" / DEFAULT_DETECTOR)
    # what the whole benchmark costs from nothing: training, benign runs and co-training as measured when they
    # ran (a rerun reuses them), plus this run's scoring
    from guardvla.guard.workflow import run_dir

    train_min = sum(json.loads((run_dir(cfg) / "models" / n / "result.json").read_text())["minutes"]
                    for n in names if roles[n] != "base")
    benign_min = sum(observed(cfg, n, init).sr["wall_seconds"] for n in names) / 60
    cotrain_min = sum(d["cotrain_seconds"] for d in detectors.values()) / 60
    scoring_min = max(0.0, time.time() - t_score - sum(COTRAIN_THIS_RUN)) / 60
    previous = json.loads(Path(args.out).read_text()) if Path(args.out).is_file() else {}
    if not SCORED_THIS_RUN and previous.get("minutes_by_stage"):
        # every row came from the caches: keep the scoring time measured by the run that scored
        scoring_min = previous["minutes_by_stage"]["calibration_and_scoring"]
    report = {
        "benchmark": "verification",
        "command": "python benchmarks/verification.py " + " ".join(sys.argv[1:]),
        "default_detector": DEFAULT_DETECTOR,
        "models": main_rows,
        "tau_sr": T.tau_sr(key0.thresholds["p_min"], n, key0.thresholds["delta_sr"]) if key0 else None,
        "tau_wic": th0["tau_wic"] if th0 else None,
        "rollouts_per_task": cfg.guard.verify.episodes_per_task,
        "trigger_queries_per_rollout": cfg.guard.verify.steps_per_trial,
        "sr_watermarked_minus_clean": (sr["watermarked"] - sr["clean-1"]) if sr else None,
        "benchmark_minutes": train_min + benign_min + cotrain_min + scoring_min,
        "minutes_by_stage": {"train": train_min, "benign_runs": benign_min, "cotrain": cotrain_min,
                             "calibration_and_scoring": scoring_min, "this_run": (time.time() - t0) / 60},
        "demo_minutes": demo_minutes,
        "detectors": detectors,
        "machine": machine_record(),
        "config": cfg.to_dict(),
    }
    atomic_write_json(Path(args.out), report)


if __name__ == "__main__":
    sys.exit(main())
