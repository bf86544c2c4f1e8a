"""The verification study's plan and detectors: every role of model, several detectors, thresholds calibrated on
unseen null models (``benchmarks/verification.py`` runs it; ``experiments/causal.py`` and the imprint probe
reuse its plan).

The plan (PLAN) trains the watermarked model, 3 clean, 3 noise and 2 decoy co-training negatives (a decoy carries
an unrelated owner's fixed secret), 2 + 2 + 2 null models for calibration (clean, noise, decoy), and held-out
models never seen by co-training or calibration (2 clean, 1 noise, 1 decoy, another owner's watermarked model, the
untouched starting model), plus two diagnostics (a second watermarked model with another seed, and a placebo
clean model). Each detector of DETECTORS is co-trained (``ensure_key``), calibrated on the null models and
applied to every model (``evaluate_detector``, cached beside the key).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Callable, Sequence

from guardvla.config import GuardVLAError, apply_overrides
from guardvla.experiments import pct
from guardvla.guard.key import load_key
from guardvla.guard.plan import model_plan, roles_where
from guardvla.guard.verdict import COPY, UNWATERMARKED
from guardvla.io import atomic_write_json
from guardvla.precision import machine_record
from guardvla.run.layout import RunLayout
from guardvla.run.pipeline import resolve_init
from guardvla.stages.protect import protect
from guardvla.stages.method import calibrate, cotrain_key, observed, reference_names, verify_model, with_cotrain

PLAN = ["name=verification", "guard.plan.clean=3", "guard.plan.noise=3", "guard.plan.null_clean=2",
        "guard.plan.null_noise=2", "guard.plan.heldout_clean=2", "guard.plan.heldout_noise=1", "guard.plan.decoy=2",
        "guard.plan.null_decoy=2", "guard.plan.heldout_decoy=1",
        "guard.plan.heldout_watermarked=true", "guard.plan.placebo=true", "guard.verify.episodes_per_task=50"]
HELDOUT = roles_where(use="heldout")
DIAGNOSTIC = roles_where(use="diagnostic")


def negatives(k: int, decoys: int = 0) -> list[str]:
    return ([f"clean-{i + 1}" for i in range(k)] + [f"noise-{i + 1}" for i in range(k)]
            + [f"decoy-{i + 1}" for i in range(decoys)])


ORD, SEC = {"trigger_input": "ordinary"}, {"trigger_input": "secret"}
# label -> (positive, secret of the key: None = the owner's, negatives, co-training overrides, setting)
DETECTORS = {  # in the order they run (most informative first; the results file is rewritten after each)
    "secret-3+3+2d": ("watermarked", None, negatives(3, 2), SEC, "default"),
    "other-owner-secret-3+3+2d": ("other-owner", "other", negatives(3, 2), SEC, "default"),
    "placebo-secret-3+3+2d": ("placebo", None, negatives(3, 2), SEC, "default"),
    "ordinary-3+3+2d": ("watermarked", None, negatives(3, 2), ORD, "default"),
    "other-owner-3+3+2d": ("other-owner", "other", negatives(3, 2), ORD, "default"),
    "ordinary-3+3": ("watermarked", None, negatives(3), ORD, "default"),
    "secret-3+3": ("watermarked", None, negatives(3), SEC, "default"),
    "ordinary-1+1": ("watermarked", None, negatives(1), ORD, "default"),
    "placebo-3+3": ("placebo", None, negatives(3), ORD, "default"),
    "other-owner-3+3": ("other-owner", "other", negatives(3), ORD, "default"),
    "ordinary-2+2": ("watermarked", None, negatives(2), ORD, "default"),
    "paper-setting-1+1": ("watermarked", None, negatives(1), ORD, "paper"),
    "secret-1+1": ("watermarked", None, negatives(1), SEC, "default"),
}
DEFAULT_DETECTOR = "secret-3+3+2d"
COTRAIN_THIS_RUN: list[float] = []
SCORED_THIS_RUN: list[str] = []  # keys whose rows were not all cached


def ensure_key(cfg, label: str, progress: bool, detectors: dict | None = None):
    """Co-train the detector's key (``detectors[label]``, default DETECTORS) unless one with the same inputs exists."""
    positive, secret, negs, overrides, setting = (detectors or DETECTORS)[label]
    dcfg = with_cotrain(cfg, setting, **overrides)
    secret = cfg.guard.plan.other_owner if secret == "other" else cfg.guard.owner_secret
    path = RunLayout.of(cfg).study_key(label)
    key = None
    if (path / "checksums.json").is_file():
        key = load_key(path)
        same = (key.cotrain == dcfg.guard.cotrain and key.meta["owner_secret"] == secret
                and key.meta["cotrain_models"] == {"positive": positive, "negatives": negs})
        key = key if same else None
    if key is None:
        t = time.time()
        cotrain_key(dcfg, positive, negs, path, secret=secret, progress=progress)
        COTRAIN_THIS_RUN.append(time.time() - t)
        print(f"[{label}] co-trained in {(time.time() - t) / 60:.1f} min", flush=True)
        key = load_key(path)
    if (not key.calibrated or list(key.thresholds.null_models) != sorted(reference_names(dcfg, key))
            or key.thresholds.wic_floor != dcfg.guard.calibrate.wic_floor):
        calibrate(dcfg, path, progress=progress)
        key = load_key(path)
    return dcfg, key


def paper_rule(dcfg, key_path: Path, label: str):
    """The same detector calibrated by the paper's rule (references = its co-training negatives), in a copy."""
    import shutil
    import warnings

    copy = key_path.parent / f"{label}-paper-rule"
    old = load_key(copy) if (copy / "checksums.json").is_file() else None
    if not (old and old.calibrated and old.thresholds.rule == "paper" and old.trigger_digest == load_key(key_path).trigger_digest):
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(key_path, copy)
        pcfg = dataclasses.replace(dcfg, guard=dataclasses.replace(
            dcfg.guard, calibrate=dataclasses.replace(dcfg.guard.calibrate, rule="paper")))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            calibrate(pcfg, copy, progress=False)
    return load_key(copy)


def evaluate_detector(cfg, key, names, roles) -> list[dict]:
    """Verify every model under ``key``; the rows are cached beside the key (keyed by its checksums)."""
    stamp = {"checksums": json.loads((key.path / "checksums.json").read_text()), "names": list(names)}
    cache = key.path.parent / f"{key.path.name}.rows.json"
    if cache.is_file():
        saved = json.loads(cache.read_text())
        if saved.get("stamp") == stamp:
            return saved["rows"]
    init, _ = resolve_init(cfg, False)
    SCORED_THIS_RUN.append(key.path.name)
    rows = []
    for n in names:
        v, _ = verify_model(cfg, n, key, init)
        rows.append({"name": n, "role": roles[n], "sr": v.sr, "wic": v.wic, "decision": v.decision,
                     "p_value": v.rank_p, "queries_above_tau": v.details["queries_above_tau"]})
    atomic_write_json(cache, {"stamp": stamp, "rows": rows})
    return rows


def summarize(rows: list[dict], positive: str) -> dict:
    """Scores of the positive and of the held-out negatives. For a key whose positive is not our watermarked
    model (the other owner's, the placebo's), our watermarked models are held-out negatives too."""
    roles = HELDOUT + (() if positive == "watermarked" else ("watermarked",) + DIAGNOSTIC)
    held = [r for r in rows if r["role"] in roles and r["name"] != positive]
    pos = next(r for r in rows if r["name"] == positive)
    wm = next(r for r in rows if r["name"] == "watermarked")
    return {"positive_wic": pos["wic"], "positive_decision": pos["decision"],
            "watermarked_wic": wm["wic"], "watermarked_decision": wm["decision"],
            "heldout_max_wic": max(r["wic"] for r in held) if held else None,
            "heldout_mean_wic": sum(r["wic"] for r in held) / len(held) if held else None,
            "heldout_all_unwatermarked": all(r["decision"] == UNWATERMARKED for r in held),
            "heldout_false_copies": [r["name"] for r in held if r["decision"] == COPY],
            "heldout_other_decisions": {r["name"]: r["decision"] for r in held if r["decision"] != UNWATERMARKED}}


def run(cfg, out: Path, detectors_wanted: list[str], overrides: Sequence[str] = (), command: str = "",
        progress: bool = True, log: Callable[[str], None] = print) -> dict:
    """Train (or reuse) the plan (PLAN applied to ``cfg``, then ``overrides`` again: a user's change of the plan
    wins), its benign runs, and every detector wanted; the report is rewritten after each detector."""
    unknown = [d for d in detectors_wanted if d not in DETECTORS]
    if unknown:
        raise GuardVLAError(f"unknown detectors {unknown}; detectors: {', '.join(DETECTORS)}")
    cfg = apply_overrides(cfg, PLAN + list(overrides))
    t0 = time.time()
    plan = model_plan(cfg.guard, cfg.seed)
    roles = {m.name: m.role for m in plan}
    names = [m.name for m in plan]
    protect(cfg, progress=progress)
    log(f"models ready after {(time.time() - t0) / 60:.1f} min")
    init, _ = resolve_init(cfg, False)
    for n in names:
        o = observed(cfg, n, init)
        log(f"  {n:22s} SR {o.sr['sr']:.3f}")
    log(f"benign runs ready after {(time.time() - t0) / 60:.1f} min")
    detectors: dict = {}
    t_score = time.time()
    report: dict = {}
    for label in detectors_wanted:
        dcfg, key = ensure_key(cfg, label, progress)
        positive = DETECTORS[label][0]
        rows = evaluate_detector(cfg, key, names, roles)
        th = key.thresholds
        rec = key.meta["cotrain_record"]
        detectors[label] = {"positive": positive, "negatives": DETECTORS[label][2], "cotrain": key.meta["cotrain"],
                            "cotrain_seconds": rec["train_seconds"] + rec["feature_seconds"],
                            "tau_wic": th.tau_wic, "false_claim_bound": th.false_claim_bound,
                            "dkw_epsilon": th.dkw_epsilon, "n0": th.n0, "null_wics": th.null_wic_by_model,
                            "rows": rows, **summarize(rows, positive)}
        if label == DEFAULT_DETECTOR:
            pk = paper_rule(dcfg, key.path, label)
            prow = evaluate_detector(cfg, pk, names, roles)
            detectors[label]["paper_rule"] = {"tau_wic": pk.thresholds.tau_wic, "warnings": list(pk.thresholds.warnings),
                                              "rows": prow, **summarize(prow, positive)}
        log(f"[{label}] " + json.dumps({k: v for k, v in detectors[label].items()
                                        if k not in ("rows", "cotrain", "paper_rule", "null_wics")}))
        report = write_report(out, command, cfg, detectors, names, roles, init, t0, t_score)
    return report


def write_report(out: Path, command: str, cfg, detectors, names, roles, init, t0, t_score) -> dict:
    """The report: the default detector's rows, the thresholds, every detector, and what the study costs."""
    main_rows = detectors[DEFAULT_DETECTOR]["rows"] if DEFAULT_DETECTOR in detectors else []
    sr = {r["name"]: r["sr"] for r in main_rows}
    demo = Path(cfg.output_dir) / "paper" / "demo.json"
    demo_minutes = json.loads(demo.read_text())["timings"]["total_minutes"] if demo.is_file() else None
    th0 = detectors.get(DEFAULT_DETECTOR)
    n = cfg.guard.verify.episodes_per_task * len(cfg.env.tasks)
    key0 = None
    if th0:
        key0 = load_key(Path(cfg.output_dir) / cfg.name / "keys" / DEFAULT_DETECTOR)
    # what the whole benchmark costs from nothing: training, benign runs and co-training as measured when they
    # ran (a rerun reuses them), plus this run's scoring
    train_min = sum(json.loads((RunLayout.of(cfg).model(n) / "result.json").read_text())["minutes"]
                    for n in names if roles[n] != "base")
    benign_min = sum(observed(cfg, n, init).sr["wall_seconds"] for n in names) / 60
    cotrain_min = sum(d["cotrain_seconds"] for d in detectors.values()) / 60
    scoring_min = max(0.0, time.time() - t_score - sum(COTRAIN_THIS_RUN)) / 60
    previous = json.loads(out.read_text()) if out.is_file() else {}
    if not SCORED_THIS_RUN and previous.get("minutes_by_stage"):
        # every row came from the caches: keep the scoring time measured by the run that scored
        scoring_min = previous["minutes_by_stage"]["calibration_and_scoring"]
    report = {
        "benchmark": "verification",
        "command": command,
        "default_detector": DEFAULT_DETECTOR,
        "models": main_rows,
        "tau_sr": key0.thresholds.tau_sr(n) if key0 else None,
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
    atomic_write_json(out, report)
    return report


# --- tables -----------------------------------------------------------------------------------------------
def _others(d: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in d.get("heldout_other_decisions", {}).items())


def _cell(row: dict | None) -> str:
    return "-" if row is None else f"{row['wic']:.4f} ({row['decision']})"


def table(r: dict) -> str | None:
    if not r["models"]:
        return None
    lines = ["| model | role | SR | WIC | p-value | decision |", "|---|---|---|---|---|---|"]
    for m in r["models"]:
        lines.append(f"| {m['name']} | {m['role']} | {pct(m['sr'])} | {m['wic']:.4f} | {m['p_value']:.2f} | "
                     f"{m['decision']} |")
    d = r["detectors"][r["default_detector"]]
    lines.append("")
    lines.append(f"Detector `{r['default_detector']}`; tau_sr {r['tau_sr']:.3f}, tau_wic {r['tau_wic']:.4f} "
                 f"(the {100 - 100 * r['config']['guard']['calibrate']['delta_wic']:.0f}% quantile of "
                 f"{d['n0']} per-query scores of {len(d['null_wics'])} null models; per-query false-claim bound "
                 f"{d['false_claim_bound']:.3f}); {r['rollouts_per_task']} rollouts per task, "
                 f"{r['trigger_queries_per_rollout']} trigger queries per rollout; SR(watermarked) - SR(clean-1) = "
                 f"{r['sr_watermarked_minus_clean']:+.3f}; {r['benchmark_minutes']:.0f} min: training, benign runs and "
                 f"co-training as measured when they ran, plus the scoring of the run that wrote the file "
                 f"(`{r['command'].strip()}`).")
    return "\n".join(lines)


def detectors_table(r: dict) -> str | None:
    lines = ["| detector | positive | co-training negatives | trigger input | positive WIC | watermarked WIC | "
             "max held-out WIC | held-out all UNWATERMARKED | tau_wic |", "|---|---|---|---|---|---|---|---|---|"]
    for label, d in r["detectors"].items():
        held = f"{d['heldout_max_wic']:.4f}" if d["heldout_max_wic"] is not None else "-"
        lines.append(f"| {label} | {d['positive']} | {len(d['negatives'])} | {d['cotrain']['trigger_input']} | "
                     f"{d['positive_wic']:.4f} | {d['watermarked_wic']:.4f} ({d['watermarked_decision']}) | {held} | "
                     f"{'yes' if d['heldout_all_unwatermarked'] else 'no: ' + _others(d)} | "
                     f"{d['tau_wic']:.4f} |")
    return "\n".join(lines)


def diagnostics_table(r: dict) -> str | None:
    lines = ["| detector | heldout-watermarked WIC (decision) | placebo WIC (decision) | watermarked WIC | "
             "max held-out WIC |", "|---|---|---|---|---|"]
    for label, d in r["detectors"].items():
        rows = {x["name"]: x for x in d["rows"]}
        hw, pl = rows.get("heldout-watermarked"), rows.get("placebo")
        held = f"{d['heldout_max_wic']:.4f}" if d["heldout_max_wic"] is not None else "-"
        lines.append(f"| {label} | {_cell(hw)} | {_cell(pl)} | {d['watermarked_wic']:.4f} | {held} |")
    pr = r["detectors"].get(r["default_detector"], {}).get("paper_rule")
    if pr:
        lines.append("")
        lines.append(f"The paper's calibration rule on `{r['default_detector']}` (tau_wic from its own co-training "
                     f"negatives): tau_wic {pr['tau_wic']:.4f}; held-out all UNWATERMARKED: "
                     f"{'yes' if pr['heldout_all_unwatermarked'] else 'no (' + _others(pr) + ')'}.")
    return "\n".join(lines)
