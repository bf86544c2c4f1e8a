"""The trigger-module ablation (benchmarks/ablation.py): its tables, and what the head-only design has to read.

``separability`` measures why a head alone can (or cannot) tell the models apart: with each model's own
projector, H_c sees only the pooled LLM states z of each model; it measures, per model against the watermarked
one, how far the same frame moves z (against how far another frame moves it) and how well a linear probe on z
tells the two models apart on frames it was not fitted on, with the owner's secret in the frames and without.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from guardvla.guard.plan import roles_where
from guardvla.guard.trigger import Frames, pooled, text_batch, vision_features
from guardvla.models import VLA

def table(r: dict) -> str | None:
    """Per trigger module: trainable parameters and WIC (mean +- spread over co-training seeds) per model."""
    names = list(r["modules"][0]["wic"])
    lines = ["| trigger module | trainable params | " + " | ".join(
        f"{n} ({r['modules'][0]['wic'][n]['role']})" for n in names) + " | co-training min |",
        "|---|---|" + "---|" * len(names) + "---|"]
    for m in r["modules"]:
        cells = [f"{100 * m['wic'][n]['mean']:.2f} +- {100 * m['wic'][n]['std']:.2f}" for n in names]
        lines.append(f"| {m['module']} | {m['trainable_params']:,} | " + " | ".join(cells)
                     + f" | {m['cotrain_minutes']:.1f} |")
    lines.append("")
    lines.append(f"WIC in %, mean +- standard deviation over co-training seeds {r['modules'][0]['seeds']}; "
                 f"co-trained on {r['positive']} against {', '.join(r['negatives'])}; the other models were never "
                 f"seen by the trigger modules. `{r['command'].strip()}`")
    return "\n".join(lines)


UNSEEN_ROLES = roles_where(innocent=True, use=("null", "heldout"))
"""Innocent models the trigger modules never saw (guard/plan.py's role table)."""


def values(r: dict) -> dict[str, str]:
    """The numbers docs/ablation.md quotes: per module, the highest WIC of a model the trigger modules never saw
    (over every seed: ``<module>.unseen_max``, with ``_model`` and ``_seed``) and the range of those models' means
    over seeds (``<module>.unseen_mean_min`` / ``_max``)."""
    roles = {n: v["role"] for n, v in r["modules"][0]["wic"].items()}
    unseen = [n for n, role in roles.items() if role in UNSEEN_ROLES]
    out = {}
    for m in r["modules"]:
        mod = m["module"]
        runs = [v for v in r["runs"].values() if v["module"] == mod]
        top, model, seed = max((v["wic"][n], n, v["seed"]) for v in runs for n in unseen)
        means = [m["wic"][n]["mean"] for n in unseen]
        out.update({f"{mod}.unseen_max": f"{top:.3f}", f"{mod}.unseen_max_model": model,
                    f"{mod}.unseen_max_seed": str(seed), f"{mod}.unseen_mean_min": f"{min(means):.3f}",
                    f"{mod}.unseen_mean_max": f"{max(means):.3f}"})
    return out


@torch.no_grad()
def head_inputs(model: VLA, frames: Frames, pool: str, chunk: int = 128) -> torch.Tensor:
    """z: what the head-only design's H_c reads, the model's own projector on its own V, pooled L states, layer
    normalised as H_c's first layer does (without its affine part); float32 (F, hidden)."""
    feats, out = vision_features(model, frames, chunk), []
    for s in range(0, len(frames), chunk):
        sub = frames.take(slice(s, s + chunk))
        o = model.run_llm(model.projector(feats[s : s + chunk]), text_batch(model, sub))
        out.append(F.layer_norm(pooled(o, pool), (model.cfg.hidden_size,)).cpu())
    return torch.cat(out)


def probe_accuracy(a: torch.Tensor, b: torch.Tensor, seed: int = 0, steps: int = 200) -> float:
    """Held-out accuracy of a logistic-regression probe telling rows of ``a`` from rows of ``b`` (the same frames
    through two models): fitted (L-BFGS, weak L2) on a random half of the frames, scored on the other half."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(a), generator=g)
    fit, test = idx[: len(a) // 2], idx[len(a) // 2:]
    mu, sd = a[fit].mean(0), torch.cat([a[fit], b[fit]]).std(0).clamp_min(1e-6)
    x = torch.cat([a[fit], b[fit]]).sub(mu).div(sd)
    y = torch.cat([torch.ones(len(fit)), torch.zeros(len(fit))])
    w, bias = torch.zeros(x.shape[1], requires_grad=True), torch.zeros((), requires_grad=True)
    opt = torch.optim.LBFGS([w, bias], max_iter=steps, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = F.binary_cross_entropy_with_logits(x @ w + bias, y) + 1e-4 * w.square().sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        pa, pb = (a[test] - mu) / sd @ w + bias, (b[test] - mu) / sd @ w + bias
        return float(((pa > 0).float().mean() + (pb <= 0).float().mean()) / 2)


def separability(models: dict[str, VLA], positive: str, frames: dict[str, Frames], pool: str,
                 roles: dict[str, str]) -> dict[str, Any]:
    """Per model against ``positive``, for each set of ``frames`` (e.g. 'secret', 'plain'; the same frames
    through every model): ``shift``, the mean distance between the two models' z on the same frame over the mean
    distance between the positive's z on two different frames (how much of z is the model, how much the frame),
    and ``probe``, the held-out accuracy of a linear probe telling the two models' z apart (0.5: chance)."""
    out: dict[str, Any] = {"positive": positive, "pool": pool, "frames": {k: len(f) for k, f in frames.items()},
                           "models": {}}
    for kind, fr in frames.items():
        z = {n: head_inputs(m, fr, pool) for n, m in models.items()}
        zp = z[positive]
        other = torch.randperm(len(zp), generator=torch.Generator().manual_seed(1))  # another frame for each
        spread = float((zp - zp[other]).norm(dim=1).mean())
        for n, zn in z.items():
            if n == positive:
                continue
            rec = out["models"].setdefault(n, {"role": roles.get(n)})
            rec[kind] = {"shift": float((zp - zn).norm(dim=1).mean()) / spread, "probe": probe_accuracy(zp, zn)}
    return out


def separability_table(report: dict) -> str | None:
    """Per model: the shift and the probe accuracy with and without the secret in the frames (None until the
    ablation ran with --separability)."""
    r = report.get("separability")
    if r is None:
        return None
    kinds = list(r["frames"])
    lines = ["| model | role | " + " | ".join(f"shift ({k}) | probe accuracy ({k})" for k in kinds) + " |",
             "|---|---|" + "---|---|" * len(kinds)]
    for n, rec in r["models"].items():
        lines.append(f"| {n} | {rec['role']} | " + " | ".join(
            f"{rec[k]['shift']:.3f} | {100 * rec[k]['probe']:.1f}%" for k in kinds) + " |")
    lines += ["", f"Against {r['positive']}, on {', '.join(f'{v} {k} frames' for k, v in r['frames'].items())} (the "
              f"same frames through every model); z: the pooled ('{r['pool']}') LLM states the head-only H_c reads; "
              "shift: mean |z_w(x) - z_m(x)| over mean |z_w(x) - z_w(x')|; probe: held-out accuracy of a linear probe "
              "(50%: chance)."]
    return "\n".join(lines)
