"""Trigger-module ablation (the paper's Table 4): what is swapped in trigger mode besides the head.

    python benchmarks/ablation.py [--preset paper] [--seeds 0,1,2] [--modules head,featurizer,projector]
                                  [--separability]

On the demo run (runs/<preset>, made by ``guardvla demo`` if missing), for each trigger module and co-training
seed: co-train on the demo's positive (watermarked) and negatives with the demo's co-training config but
``trigger_module`` set (guard/trigger.py: 'head' = H_c alone on each model's own projector, 'featurizer' = a
trigger copy of V instead of P_t, 'projector' = the method), then score every model on the trigger queries its
verification recorded (the same queries ``guardvla verify`` uses). Reported per module: trainable parameters,
and per model the WIC's mean and spread over seeds; the clean models the modules never saw (held-out and null
clean models) are the paper's failure case for the head-only design. ``--separability`` also measures what
the head alone has to read (experiments/ablation.py: how far each model's pooled LLM states lie from the
watermarked model's on the same frames, and a linear probe's held-out accuracy). Writes
benchmarks/results/ablation.json, resumable per (module, seed) measured on the same models (stages/study.py).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
SCORED = ("watermarked", "clean-1", "noise-1", "decoy-1", "heldout-clean-1", "null-clean-1", "null-noise-1",
          "other-owner", "base")
"""In co-training: watermarked, clean-1, noise-1, decoy-1; never seen by the modules: the rest."""


def main() -> int:
    from guardvla.cli.common import resolve
    from guardvla.stages.study import add_study_args, cotrain_and_score, held, open_report, study_context
    from guardvla.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_study_args(p, RESULTS / "ablation.json")
    p.add_argument("--modules", default="head,featurizer,projector")
    p.add_argument("--separability", action="store_true", help="measure what a head alone reads, per model")
    p.add_argument("--frames", type=int, default=1024, help="co-training frames --separability reads")
    args = p.parse_args()
    ctx = study_context(resolve(args), SCORED, progress=not args.no_progress)
    out = Path(args.out)
    report = open_report(out, "ablation", sys.argv[1:], ctx)
    runs = report["runs"]
    for seed in [int(s) for s in args.seeds.split(",")]:  # seeds outermost: a stopped run has every module once
        for module in [m for m in args.modules.split(",") if m]:
            tag = f"{module}-s{seed}"
            if held(report, tag, ctx.models_digest):
                continue
            r = cotrain_and_score(ctx, progress=not args.no_progress, trigger_module=module, seed=seed)
            runs[tag] = {"module": module, "seed": seed, "models": ctx.models_digest,
                         "trainable_params": r["trainable_params"],
                         "cotrain_seconds": r["cotrain_seconds"], "wic": r["wic"]}
            print(f"[{tag}] {r['trainable_params']:,} params, {r['cotrain_seconds'] / 60:.1f} min: "
                  + ", ".join(f"{n} {w:.4f}" for n, w in r["wic"].items()), flush=True)
            report["modules"] = summarize(runs, ctx.roles)
            atomic_write_json(out, report)
    report["modules"] = summarize(runs, ctx.roles)
    if args.separability:
        from guardvla.experiments.ablation import separability  # loads nine models' states: only when asked

        frames = {"plain": ctx.plain.take(slice(0, args.frames))}
        if ctx.cfg.guard.cotrain.trigger_input == "secret":
            frames = {"secret": ctx.frames.take(slice(0, args.frames)), **frames}
        report["separability"] = {"models": ctx.models_digest, **separability(
            ctx.suspects, "watermarked", frames, ctx.cfg.guard.cotrain.pool, ctx.roles)}
    atomic_write_json(out, report)
    return 0


def summarize(runs: dict, roles: dict) -> list[dict]:
    import numpy as np

    out = []
    for module in dict.fromkeys(r["module"] for r in runs.values()):
        rs = [r for r in runs.values() if r["module"] == module]
        names = list(rs[0]["wic"])
        wic = {n: {"mean": float(np.mean([r["wic"][n] for r in rs])), "std": float(np.std([r["wic"][n] for r in rs])),
                   "role": roles.get(n)} for n in names}
        unseen = [n for n in names if roles.get(n) in ("heldout-clean", "null-clean")]
        out.append({"module": module, "seeds": [r["seed"] for r in rs], "trainable_params": rs[0]["trainable_params"],
                    "cotrain_minutes": float(np.mean([r["cotrain_seconds"] for r in rs])) / 60, "wic": wic,
                    "unseen_clean_max": max(wic[n]["mean"] for n in unseen) if unseen else None})
    return out


if __name__ == "__main__":
    sys.exit(main())
