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

PLAN = ["name=verification", "guard.plan.clean=3", "guard.plan.noise=3", "guard.plan.null_clean=2",
        "guard.plan.null_noise=2", "guard.plan.heldout_clean=2", "guard.plan.heldout_noise=1", "guard.plan.decoy=2",
        "guard.plan.null_decoy=2", "guard.plan.heldout_decoy=1",
        "guard.plan.heldout_watermarked=true", "guard.plan.placebo=true", "guard.verify.episodes_per_task=50"]
HELDOUT = ("heldout-clean", "heldout-noise", "heldout-decoy", "other-owner", "base")
DIAGNOSTIC = ("heldout-watermarked", "placebo")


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
    from guardvla.guard.key import load_key
    from guardvla.guard.workflow import calibrate, cotrain_key, reference_names, run_dir, with_cotrain

    positive, secret, negs, overrides, setting = (detectors or DETECTORS)[label]
    dcfg = with_cotrain(cfg, setting, **overrides)
    secret = cfg.guard.plan.other_owner if secret == "other" else cfg.guard.owner_secret
    path = run_dir(cfg) / "keys" / label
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
    if (not key.thresholds or key.thresholds["null_models"] != sorted(reference_names(dcfg, key))
            or key.thresholds.get("wic_floor", 0.0) != dcfg.guard.calibrate.wic_floor):
        calibrate(dcfg, path, progress=progress)
        key = load_key(path)
    return dcfg, key


def paper_rule(dcfg, key_path: Path, label: str):
    """The same detector calibrated by the paper's rule (references = its co-training negatives), in a copy."""
    import shutil
    import warnings

    from guardvla.guard.key import load_key
    from guardvla.guard.workflow import calibrate

    copy = key_path.parent / f"{label}-paper-rule"
    old = load_key(copy) if (copy / "checksums.json").is_file() else None
    if not (old and old.thresholds.get("rule") == "paper" and old.trigger_digest == load_key(key_path).trigger_digest):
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
    from guardvla.guard.protect import resolve_init
    from guardvla.guard.workflow import verify_model
    from guardvla.io import atomic_write_json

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
        rec, _ = verify_model(cfg, n, key, init)
        rows.append({"name": n, "role": roles[n], "sr": rec["sr"], "wic": rec["wic"], "decision": rec["decision"],
                     "p_value": rec["null_rank_p"], "queries_above_tau": rec["queries_above_tau"]})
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
            "heldout_all_unwatermarked": all(r["decision"] == "UNWATERMARKED" for r in held),
            "heldout_false_copies": [r["name"] for r in held if r["decision"] == "COPY"],
            "heldout_other_decisions": {r["name"]: r["decision"] for r in held if r["decision"] != "UNWATERMARKED"}}
