"""The causal study: the paper's recipe against the keyed-head imprint (guard.imprint), on the verification
study's plan (``benchmarks/causal.py`` runs it; the imprint probe reuses its diagnostics).

Variant ``paper`` is the verification study's run (runs/verification) under its default detector. Variant
``keyed-head`` is the same plan with ``guard.imprint.method=keyed-head`` in runs/causal: the models without a
fixed secret (clean, noise, their null and held-out copies, placebo, base) are the very same models, linked from
runs/verification (trained there first if missing); the models with a fixed secret (watermarked,
heldout-watermarked, other-owner, every decoy) are trained again with their own keyed head. Each variant's
detectors are co-trained, calibrated on the null models and applied to every model. For every model it also
reports the imprint score through V alone (guard/imprint.py) and how far its benign actions on ordinary frames are
from the data and from clean-1.
"""

from __future__ import annotations

import json
import time

from guardvla import constants as K
from guardvla.carriers import create_carrier
from guardvla.config import apply_overrides
from guardvla.data.loader import ChunkDataset
from guardvla.experiments import pct, verification as V
from guardvla.guard.imprint import imprint_score, keyed_head, view_indices
from guardvla.guard.plan import model_plan, roles_where
from guardvla.guard.trigger import Frames, text_batch, with_secret
from guardvla.guard.verdict import COPY, UNWATERMARKED
from guardvla.io import atomic_write_json
from guardvla.models import from_pretrained
from guardvla.run.layout import RunLayout
from guardvla.run.pipeline import ensure_dataset, resolve_init
from guardvla.stages.protect import protect
from guardvla.stages.method import checkpoint, link_models, observed
from guardvla.training.augment import prepare_images

IMPRINT = ["guard.imprint.method=keyed-head", "guard.carrier_options=amplitude=8"]
"""At the default amplitude 2 the keyed head's loss stayed at ln 2 (V never learned to see the residual in 500
steps, with weight 0.5 or 5); amplitude 4 gave an imprint AUC of 0.999 and 8 of 1.0 (docs/causal.md)."""
ANCHOR = ["guard.imprint.anchor=10"]
"""Keyed head plus the feature anchor: V's features on frames without the owner's secret stay at the starting
checkpoint's (imprint_probe.json: without it the imprinted models' benign actions drift twice as far from clean-1
as one clean seed from another; with anchor 10 they stay within that spread)."""
FULL = ["guard.imprint.pairs=full"]
"""Every frame of the batch in both halves of the imprint's pairs (twice the compute): with pairs='half' the policy
saw half as many distinct samples per step, and the imprinted models' benign actions drifted (imprint_probe.json:
a8-w0.5-an10-full has action L1 0.0053 against 0.0056 for the half-batch recipe, and a stronger imprint)."""
FLOOR = ["guard.calibrate.wic_floor=0.5", "guard.plan.heldout_decoy=4"]
"""tau_wic at least 0.5 (H_c's own boundary), fixed before the three new held-out decoys were trained: under
keyed-head-anchor-full the null models scored 2e-5..6e-5, the 99% quantile fell to 0.00023, and heldout-decoy-1
(2 bits from the owner's secret) was called a COPY at a WIC of 0.0005. That decoy informed the rule, so the test of
the rule is on heldout-decoy-2..4 (secrets 4, 2 and 3 bits from the owner's), trained after it was fixed."""
FRESH = {"keyed-head-anchor-full-floor": ("heldout-decoy-2", "heldout-decoy-3", "heldout-decoy-4")}
"""Per variant, the held-out models trained after its rule was fixed (the acceptance is also reported on them)."""
CON = {"trigger_input": "secret", "contrast": True}
KEYED_DETECTORS = {  # label -> (positive, key secret, negatives, co-training overrides, setting)
    "contrast-3+3+2d": ("watermarked", None, V.negatives(3, 2), CON, "default"),
    "other-owner-contrast-3+3+2d": ("other-owner", "other", V.negatives(3, 2), CON, "default"),
    "placebo-contrast-3+3+2d": ("placebo", None, V.negatives(3, 2), CON, "default"),
    "secret-3+3+2d": ("watermarked", None, V.negatives(3, 2), V.SEC, "default"),
}
SKIP_ROLES = {v: roles_where(innocent=True, use=("cotrain", "diagnostic"))  # clean, noise, decoy, placebo
              for v in ("keyed-head-anchor", "keyed-head-anchor-full", "keyed-head-anchor-full-floor")}
"""Roles a variant neither runs in benign mode nor verifies (clean-1 is always kept, the SR reference): on 2 cores
the benign runs of all 23 models took longer than a session, and the co-training negatives' own scores are
in-sample anyway. Their imprint scores and benign actions are still measured (model_diagnostics)."""
VARIANTS = {  # name -> (run name, extra overrides, detectors, default detector)
    "paper": ("verification", [], {k: V.DETECTORS[k] for k in ("secret-3+3+2d", "other-owner-secret-3+3+2d",
                                                               "placebo-secret-3+3+2d")}, "secret-3+3+2d"),
    "keyed-head": ("causal", IMPRINT, KEYED_DETECTORS, "contrast-3+3+2d"),
    "keyed-head-anchor": ("causal-anchor", IMPRINT + ANCHOR, KEYED_DETECTORS, "contrast-3+3+2d"),
    "keyed-head-anchor-full": ("causal-anchor-full", IMPRINT + ANCHOR + FULL, KEYED_DETECTORS, "contrast-3+3+2d"),
    "keyed-head-anchor-full-floor": ("causal-anchor-full", IMPRINT + ANCHOR + FULL + FLOOR, KEYED_DETECTORS,
                                     "contrast-3+3+2d"),
}
LINK_FROM = {"keyed-head-anchor-full": "keyed-head-anchor", "keyed-head-anchor-full-floor": "keyed-head-anchor"}
"""Variants whose models without the owner's recipe (noise models at the same carrier amplitude) are the very
same as another variant's: linked from that run when it exists, trained otherwise."""
INNOCENT = V.HELDOUT  # held-out innocent roles (the acceptance: each <= 0.01 and UNWATERMARKED)


def link_plain_models(cfg, paper) -> None:
    """Link the models that neither the imprint nor the carrier changes (clean models, and noise models when the
    carrier is the paper run's), with their benign-mode observations, from the paper run."""
    same_carrier = cfg.guard.carrier_config() == paper.guard.carrier_config()
    plain = [m for m in model_plan(cfg.guard, cfg.seed) if not (m.mode == "owner" or (m.mode == "noise" and not same_carrier))]
    link_models(paper, cfg, [m.name for m in plain if m.role != "base"], subs=("models",))
    link_models(paper, cfg, [m.name for m in plain], subs=("observed",))


def model_diagnostics(cfg, names: list[str], frames: int = 256) -> dict[str, dict]:
    """Imprint score through V (the owner's keyed head on frames with vs without the owner's secret) and benign
    action distances on ordinary frames (to the data's actions and to clean-1's), cached per run."""
    import numpy as np
    import torch

    cache = RunLayout.of(cfg).diagnostics
    stamp = {"imprint": cfg.guard.imprint.to_dict(), "secret": cfg.guard.owner_secret, "frames": frames,
             "names": names}
    if cache.is_file() and json.loads(cache.read_text()).get("stamp") == stamp:
        return json.loads(cache.read_text())["models"]
    init, _ = resolve_init(cfg, False)
    ds = ChunkDataset(ensure_dataset(cfg, progress=False), chunk_size=cfg.model.chunk_size)
    idx = np.sort(np.random.default_rng(12345).choice(len(ds), size=min(frames, len(ds)), replace=False))
    b = ds.batch(idx)
    plain, target = Frames(b["images"], b[K.PROPRIO], b[K.INSTRUCTION]), b["actions"].float()
    carrier = create_carrier(cfg.guard.carrier, cfg.guard.carrier_config())
    secret = with_secret(plain, lambda x: carrier.embed(x, cfg.guard.owner_secret), view_indices(cfg.guard.views))
    imp = cfg.guard.imprint

    @torch.no_grad()
    def actions(model):
        model.eval()
        batch = {"images": prepare_images(model, plain.images, False, 0.0, None), **text_batch(model, plain)}
        return model(batch).float()

    out, ref, heads = {}, None, {}
    for n in ["clean-1"] + [n for n in names if n != "clean-1"]:
        model = from_pretrained(checkpoint(cfg, n, init))
        dim = model.vision.out_dim  # one keyed head per feature width (every model of a run shares it)
        if dim not in heads:
            heads[dim] = keyed_head(cfg.guard.owner_secret, imp.seed, dim, imp.hidden)
        head = heads[dim]
        a = actions(model)
        ref = a if ref is None else ref
        out[n] = {**imprint_score(model, head, secret.images, plain.images),
                  "action_l1_to_data": float((a - target).abs().mean()),
                  "action_l1_to_clean_1": float((a - ref).abs().mean())}
    atomic_write_json(cache, {"stamp": stamp, "models": out})
    return out


def run_variant(name: str, base_overrides: tuple, progress: bool, save, only: list[str] | None = None) -> dict:
    run, extra, detectors, default = VARIANTS[name]
    if only:
        detectors = {k: v for k, v in detectors.items() if k in only or k == default}
    cfg = apply_overrides(base_overrides[0], V.PLAN + [f"name={run}"] + extra + base_overrides[1])
    if run != "verification":
        paper = apply_overrides(base_overrides[0], V.PLAN + base_overrides[1])
        protect(paper, roles=tuple({m.role for m in model_plan(paper.guard, paper.seed) if m.mode == "clean"
                                    and m.role != "base"}), progress=progress)
        link_plain_models(cfg, paper)
        if name in LINK_FROM:
            other_run, other_extra = VARIANTS[LINK_FROM[name]][:2]
            link_plain_models(cfg, apply_overrides(base_overrides[0], V.PLAN + [f"name={other_run}"] + other_extra
                                                   + base_overrides[1]))
    t0 = time.time()
    plan = model_plan(cfg.guard, cfg.seed)
    roles = {m.name: m.role for m in plan}
    every = [m.name for m in plan]
    skip = SKIP_ROLES.get(name, ())
    names = [n for n in every if n == "clean-1" or roles[n] not in skip]
    protect(cfg, progress=progress)
    init, _ = resolve_init(cfg, False)
    srs = {}
    for n in names:
        srs[n] = observed(cfg, n, init).sr["sr"]
        print(f"  {n:22s} SR {srs[n]:.3f}  ({(time.time() - t0) / 60:.1f} min)", flush=True)
    print(f"[{name}] models and benign runs ready after {(time.time() - t0) / 60:.1f} min", flush=True)
    diag = model_diagnostics(cfg, every)
    t_score = time.time()
    result = {"run": run, "overrides": extra, "imprint": cfg.guard.imprint.to_dict(), "default_detector": default,
              "roles": roles, "not_verified_roles": [r for r in skip], "sr": srs, "sr_watermarked_minus_clean": srs["watermarked"] - srs["clean-1"], "diagnostics": diag,
              "detectors": {}}
    for label in detectors:
        _, key = V.ensure_key(cfg, label, progress, detectors)
        rows = V.evaluate_detector(cfg, key, names, roles)
        positive = detectors[label][0]
        result["detectors"][label] = {"positive": positive, "cotrain": key.meta["cotrain"],
                                      "cotrain_seconds": key.meta["cotrain_record"]["train_seconds"]
                                      + key.meta["cotrain_record"]["feature_seconds"],
                                      "tau_wic": key.thresholds.tau_wic,
                                      "false_claim_bound": key.thresholds.false_claim_bound, "rows": rows,
                                      "tau_wic_quantile": key.thresholds.tau_wic_quantile,
                                      "wic_floor": key.thresholds.wic_floor,
                                      **V.summarize(rows, positive), **acceptance(rows, positive, FRESH.get(name))}
        print(f"[{name}/{label}] " + json.dumps({k: v for k, v in result["detectors"][label].items()
                                                 if k not in ("rows", "cotrain")}), flush=True)
        main = result["detectors"][default]
        result.update(models=main["rows"], tau_wic=main["tau_wic"], tau_sr=tau_sr(cfg, key) if label == default
                      else result.get("tau_sr"), rollouts_per_task=cfg.guard.verify.episodes_per_task,
                      trigger_queries_per_rollout=cfg.guard.verify.steps_per_trial, minutes=(time.time() - t0) / 60,
                      minutes_by_stage=stage_minutes(cfg, every, names, roles, result["detectors"], t_score))
        result["benchmark_minutes"] = sum(result["minutes_by_stage"].values())
        save(result)  # after every detector: a long run that is stopped keeps what it measured
    return result


FIXED_SECRET_ROLES = roles_where(data="owner")
CLEAN_SEED_ROLES = roles_where(data="clean", trained=True)


def permutation_p(a: list[float], b: list[float]) -> float:
    """Exact two-sided permutation test of the difference of means of two small samples."""
    import itertools

    import numpy as np

    x = np.array(a + b)
    observed = abs(np.mean(a) - np.mean(b))
    hits = total = 0
    for idx in itertools.combinations(range(len(x)), len(a)):
        mask = np.zeros(len(x), dtype=bool)
        mask[list(idx)] = True
        hits += abs(x[mask].mean() - x[~mask].mean()) >= observed - 1e-12
        total += 1
    return float(hits / total)


def benign_actions(result: dict) -> dict:
    """Acceptance 2's second half: are the benign actions (on frames without any secret) of the models trained with
    a fixed secret distributed like those of clean models that differ only in their seed? Per statistic (L1 to the
    data, L1 to clean-1) the two groups' values and an exact permutation test of their means."""
    roles = result.get("roles") or {m["name"]: m["role"] for m in result["models"]}
    dg = result["diagnostics"]
    clean = [n for n, r in roles.items() if r in CLEAN_SEED_ROLES and n != "clean-1" and n in dg]
    fixed = [n for n, r in roles.items() if r in FIXED_SECRET_ROLES and n in dg]
    out = {"clean_seeds": clean, "fixed_secret": fixed}
    for k in ("action_l1_to_data", "action_l1_to_clean_1"):
        a, b = [dg[n][k] for n in clean], [dg[n][k] for n in fixed]
        out[k] = {"clean_seeds": a, "fixed_secret": b, "permutation_p": permutation_p(a, b),
                  "fixed_minus_clean_mean": sum(b) / len(b) - sum(a) / len(a)}
    out["unchanged"] = all(out[k]["permutation_p"] >= 0.05 for k in ("action_l1_to_data", "action_l1_to_clean_1"))
    return out


def tau_sr(cfg, key) -> float:
    n = cfg.guard.verify.episodes_per_task * len(cfg.env.tasks)
    return key.thresholds.tau_sr(n)


def stage_minutes(cfg, trained: list[str], names: list[str], roles: dict, detectors: dict, t_score: float) -> dict:
    """What the variant costs from nothing, as in verification.json: training and benign runs as measured when
    they ran (linked models count with their own times), co-training of its detectors, and this run's scoring."""
    init, _ = resolve_init(cfg, False)
    train = sum(json.loads((RunLayout.of(cfg).model(n) / "result.json").read_text())["minutes"]
                for n in trained if roles[n] != "base")
    benign = sum(observed(cfg, n, init).sr["wall_seconds"] for n in names) / 60
    cotrain = sum(d["cotrain_seconds"] for d in detectors.values()) / 60
    scoring = max(0.0, (time.time() - t_score) / 60 - cotrain)
    return {"train": train, "benign_runs": benign, "cotrain": cotrain, "calibration_and_scoring": scoring}


def acceptance(rows: list[dict], positive: str, fresh: tuple[str, ...] | None = None) -> dict:
    """The causal issue's test: the held-out watermarked model is a COPY with WIC >= 0.9, and every held-out
    innocent model is UNWATERMARKED with WIC <= 0.01. With ``fresh`` (held-out models trained after the variant's
    rule was fixed), the same test on those innocents alone is reported beside it."""
    if positive != "watermarked":
        return {}
    hw = next((r for r in rows if r["role"] == "heldout-watermarked"), None)
    innocent = [r for r in rows if r["role"] in INNOCENT]

    def passed(models):
        return bool(hw and hw["decision"] == COPY and hw["wic"] >= 0.9
                    and all(r["decision"] == UNWATERMARKED and r["wic"] <= 0.01 for r in models))

    out = {"heldout_watermarked_wic": hw["wic"] if hw else None,
           "heldout_watermarked_decision": hw["decision"] if hw else None,
           "innocent_max_wic": max(r["wic"] for r in innocent), "causal_test_passed": passed(innocent)}
    if fresh:
        new = [r for r in innocent if r["name"] in fresh]
        out.update(fresh_heldout=list(fresh), fresh_max_wic=max(r["wic"] for r in new),
                   fresh_causal_test_passed=passed(new))
    return out


# --- tables -----------------------------------------------------------------------------------------------
def _cell(row: dict | None) -> str:
    return "-" if row is None else f"{row['wic']:.4f} ({row['decision']})"


def table(r: dict) -> str | None:
    """One row per (variant, detector): what the causal test asks and what each detector gives."""
    lines = ["| variant | detector | positive | contrast | positive WIC | watermarked | heldout-watermarked | "
             "max innocent WIC | innocents all UNWATERMARKED | tau_wic | causal test | on fresh held-out decoys |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for v, res in r["variants"].items():
        for label, d in res["detectors"].items():
            rows = {x["name"]: x for x in d["rows"]}
            innocent = [x for x in d["rows"] if x["role"] in INNOCENT and x["name"] != d["positive"]]
            test, fresh = d.get("causal_test_passed"), d.get("fresh_causal_test_passed")
            tau = f"{d['tau_wic']:.4f}" + (f" (quantile {d['tau_wic_quantile']:.4f})" if d.get("wic_floor") else "")
            fresh_cell = "-" if fresh is None else (f"{'passed' if fresh else 'failed'} (max WIC "
                                                    f"{d['fresh_max_wic']:.5f})")
            lines.append(f"| {v} | {label} | {d['positive']} | {'yes' if d['cotrain'].get('contrast') else 'no'} | "
                         f"{d['positive_wic']:.4f} | {_cell(rows.get('watermarked'))} | "
                         f"{_cell(rows.get('heldout-watermarked'))} | {max(x['wic'] for x in innocent):.4f} | "
                         f"{'yes' if all(x['decision'] == UNWATERMARKED for x in innocent) else 'no'} | "
                         f"{tau} | {'-' if test is None else ('passed' if test else 'failed')} | {fresh_cell} |")
    return "\n".join(lines)


def models_table(r: dict) -> str | None:
    """Per model: SR, WIC under each variant's default detector, the imprint through V and the benign actions."""
    if not r["variants"]:
        return None
    variants = list(r["variants"])
    head = "| model | role | " + " | ".join(f"SR {v} | WIC {v} | imprint {v} (AUC) | action L1 {v}" for v in variants) + " |"
    lines = [head, "|---|---|" + "---|" * (4 * len(variants))]
    models = {}
    for v in variants:  # every model of any variant, in the order they first appear
        models.update({m["name"]: m for m in r["variants"][v]["models"]})
    for m in models.values():
        cells = []
        for v in variants:
            res = r["variants"][v]
            row = next((x for x in res["models"] if x["name"] == m["name"]), None)
            dg = res["diagnostics"].get(m["name"])
            cells += [pct(row["sr"]) if row else "-", f"{row['wic']:.4f} ({row['decision']})" if row else "-",
                      f"{dg['imprint']:+.3f} ({dg['auc']:.2f})" if dg else "-",
                      f"{dg['action_l1_to_data']:.4f}" if dg else "-"]
        lines.append(f"| {m['name']} | {m['role']} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("WIC under each variant's default detector (" + ", ".join(
        f"{v}: `{r['variants'][v]['default_detector']}`" for v in variants) + "); imprint: the owner's keyed head "
        "on V's features, mean p(frame with the owner's secret) - mean p(same frame without), over 256 training "
        "frames; action L1: benign actions on those frames (no secret) against the data's, normalised units. "
        + "; ".join(f"SR(watermarked) - SR(clean-1) {v}: {r['variants'][v]['sr_watermarked_minus_clean']:+.3f}"
                    for v in variants) + ". Each variant: `python benchmarks/causal.py --no-progress --variants "
        "NAME`")
    return "\n".join(lines)


def actions_table(r: dict) -> str | None:
    """Per variant: SR of the watermarked model against clean-1, and the benign actions of the models trained with
    a fixed secret against clean models that differ only in their seed (causal.json, ``benign_actions``)."""
    if not any("benign_actions" in v for v in r["variants"].values()):
        return None
    lines = ["| variant | SR watermarked / clean-1 (rollouts per task) | action L1 to data: clean seeds / with a "
             "fixed secret (p) | action L1 to clean-1: other clean seeds / with a fixed secret (p) | unchanged |",
             "|---|---|---|---|---|"]
    for v, res in r["variants"].items():
        b = res.get("benign_actions")
        if b is None:
            continue

        def cell(k):
            a, f = b[k]["clean_seeds"], b[k]["fixed_secret"]
            return (f"{min(a):.4f}-{max(a):.4f} / {min(f):.4f}-{max(f):.4f} "
                    f"(p {b[k]['permutation_p']:.4f})")

        sr = res["sr"]
        lines.append(f"| {v} | {sr['watermarked']:.3f} / {sr['clean-1']:.3f} ({res['rollouts_per_task']}) | "
                     f"{cell('action_l1_to_data')} | {cell('action_l1_to_clean_1')} | "
                     f"{'yes' if b['unchanged'] else 'no'} |")
    lines.append("")
    lines.append("Clean seeds: the clean models besides clean-1 (co-training, null, held-out, placebo: 7); with a fixed "
                 "secret: the watermarked, held-out watermarked, other owner's and every decoy model (8). Action L1 "
                 "on 256 training frames without any secret, normalised units; p: exact two-sided permutation test "
                 "of the two groups' means; unchanged: p >= 0.05 for both.")
    return "\n".join(lines)
