"""``guardvla demo``: the whole method on the embedded default, end to end.

Data and base (reused or generated) -> every model of the plan (three variants, calibration-only null models,
held-out negatives) -> co-training of the owner's key and of the other owner's key -> calibration on the null
models -> swap-and-detect verification of every model -> a Table-2-style table, demo.json and report.md.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from guardvla.runconfig import RunConfig
from guardvla.guard.key import load_key
from guardvla.guard.plan import NEGATIVE_ROLES, model_plan
from guardvla.guard.report import table, write_report
from guardvla.guard.verdict import Thresholds
from guardvla.io import atomic_write_json, atomic_write_text
from guardvla.precision import machine_record
from guardvla.run.ownership import resolve_secrets
from guardvla.run.pipeline import resolve_init, run_dir
from guardvla.stages.protect import protect
from guardvla.stages.method import calibrate, cotrain_key, key_dir, verify_model


def cotrain_negatives(cfg: RunConfig) -> list[str]:
    """The plan's co-training negatives: its clean, noise and decoy models (and the base with plan.base_negative)."""
    roles = NEGATIVE_ROLES + (("base",) if cfg.guard.plan.base_negative else ())
    return [m.name for m in model_plan(cfg.guard, cfg.seed) if m.role in roles]


def verify_all(cfg: RunConfig, key_path: Path, names: list[str], out: Path, progress: bool = True) -> list[dict]:
    """Verify each named model of the plan under one key; a report per model under ``out/<name>/``."""
    init, _ = resolve_init(cfg, progress)
    key = load_key(key_path)
    roles = {m.name: m.role for m in model_plan(cfg.guard, cfg.seed)}
    rows = []
    for name in names:
        v, scores = verify_model(cfg, name, key, init, progress)
        v.details["role"] = roles[name]
        (out / name).mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / name / "result.json", v.to_dict())
        write_report(out / name, v, scores, key.thresholds.reference_histogram)
        rows.append({"name": name, "role": roles[name], "sr": v.sr, "wic": v.wic, "decision": v.decision,
                     "p_value": v.p_value, "log10_p": v.details["log10_p"], "queries": v.queries,
                     "wic_decision": v.details["wic_decision"]})
    return rows


def prepare_keys(cfg: RunConfig, progress: bool = True, other_owner: bool = True,
                 roles: tuple[str, ...] | None = None) -> tuple[dict[str, Path], dict[str, Thresholds], dict[str, float]]:
    """Every model of the plan (``roles``: those of these roles only), the owner's key (and the other owner's,
    when the plan has one and ``other_owner``) co-trained and calibrated on the null models; each stage reused
    when done. Returns the keys' folders, their thresholds and the minutes of each stage."""
    cfg = resolve_secrets(cfg)
    t0 = time.time()
    timings: dict[str, float] = {}
    protect(cfg, roles=roles, progress=progress)
    timings["protect_minutes"] = (time.time() - t0) / 60
    negatives = cotrain_negatives(cfg)
    t = time.time()
    cotrain_key(cfg, "watermarked", negatives, key_dir(cfg), progress=progress)
    keys = {"owner": key_dir(cfg)}
    if other_owner and cfg.guard.plan.other_owner:
        cotrain_key(cfg, "other-owner", negatives, key_dir(cfg, "other-owner"), secret=cfg.guard.plan.other_owner,
                    progress=progress)
        keys["other-owner"] = key_dir(cfg, "other-owner")
    timings["cotrain_minutes"] = (time.time() - t) / 60
    t = time.time()
    thresholds = {label: calibrate(cfg, path, progress=progress) for label, path in keys.items()}
    timings["calibrate_minutes"] = (time.time() - t) / 60
    return keys, thresholds, timings


def finished_calls(path: Path) -> list[dict[str, float]]:
    """The stage minutes of each earlier finished call of a demo, from its demo.json (none when missing)."""
    if not path.is_file():
        return []
    prev = json.loads(path.read_text())
    return prev.get("calls") or ([prev["timings"]] if "timings" in prev else [])


def run_demo(cfg: RunConfig, progress: bool = True) -> dict[str, Any]:
    """The whole demo; ``timings`` in demo.json sum the stage minutes over every finished call (``calls``), so
    a call that reuses finished stages keeps the minutes of the call that made them."""
    cfg = resolve_secrets(cfg)
    t0 = time.time()
    out = run_dir(cfg)
    keys, thresholds, timings = prepare_keys(cfg, progress)
    t = time.time()
    names = [m.name for m in model_plan(cfg.guard, cfg.seed)]
    rows = verify_all(cfg, keys["owner"], names, out / "verify", progress)
    other_rows = []
    if "other-owner" in keys:
        other_rows = verify_all(cfg, keys["other-owner"], ["other-owner", "watermarked"], out / "verify-other-owner",
                                progress)
    timings["verify_minutes"] = (time.time() - t) / 60
    timings["total_minutes"] = (time.time() - t0) / 60
    calls = finished_calls(out / "demo.json") + [timings]
    timings = {k: sum(c.get(k, 0.0) for c in calls) for k in timings}  # a stage reused in a later call adds ~0
    th = thresholds["owner"]
    ev = load_key(keys["owner"]).evidence
    record = {"preset": cfg.name, "imprint_method": cfg.guard.imprint.method, "machine": machine_record(),
              "models": rows, "other_owner_key": other_rows,
              "tau_wic": th.tau_wic, "alpha": ev.alpha if ev else None,
              "decision_rule": "exact p-value <= alpha (docs/evidence.md)" if ev else "WIC >= tau_wic (the paper's)",
              "p_min": th.p_min, "false_claim_bound": th.false_claim_bound, "null_models": list(th.null_models),
              "trigger_input": cfg.guard.cotrain.trigger_input,
              "rollouts_per_task": cfg.guard.verify.episodes_per_task, "timings": timings, "calls": calls}

    record["tau_sr"] = th.tau_sr(cfg.guard.verify.episodes_per_task * len(cfg.env.tasks))
    atomic_write_json(out / "demo.json", record)
    md = [f"# GuardVLA demo ({cfg.name})", "", "Under the owner's key:", "", table(rows), ""]
    if other_rows:
        md += ["Under the other owner's key:", "", table(other_rows), ""]
    md += [(f"COPY when the exact p-value is at most alpha {ev.alpha:g} (docs/evidence.md); " if ev else "")
           + f"tau_sr {record['tau_sr']:.3f}, tau_wic {record['tau_wic']:.4f} "
           + (f"(calibrated on {', '.join(th.null_models)}); " if th.null_models else "(H_c's own boundary); ")
           + f"{record['rollouts_per_task']} rollouts per task; {timings['total_minutes']:.1f} min", "",
           "Per-model reports: verify/<model>/report.md", ""]
    atomic_write_text(out / "demo.md", "\n".join(md))
    return record
