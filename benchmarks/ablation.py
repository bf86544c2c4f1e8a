"""Trigger-module ablation (the paper's Table 4): what is swapped in trigger mode besides the head.

    python benchmarks/ablation.py [--preset default] [--seeds 0,1,2] [--modules head,featurizer,projector]

On the demo run (runs/<preset>, made by ``guardvla demo`` if missing), for each trigger module and co-training
seed: co-train on the demo's positive (watermarked) and negatives with the demo's co-training config but
``trigger_module`` set (guard/trigger.py: 'head' = H_c alone on each model's own projector, 'featurizer' = a
trigger copy of V instead of P_t, 'projector' = the method), then score every model on the trigger queries its
verification recorded (the same queries ``guardvla verify`` uses). Reported per module: trainable parameters,
and per model the WIC's mean and spread over seeds; the clean models the modules never saw (held-out and null
clean models) are the paper's failure case for the head-only design. Writes benchmarks/results/ablation.json,
resumable per (module, seed).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
SCORED = ("watermarked", "clean-1", "noise-1", "decoy-1", "heldout-clean-1", "null-clean-1", "null-noise-1",
          "other-owner", "base")
"""In co-training: watermarked, clean-1, noise-1, decoy-1; never seen by the modules: the rest."""


def main() -> int:
    import numpy as np
    import torch

    from guardvla.cli.common import resolve
    from guardvla.guard.demo import cotrain_negatives, run_demo
    from guardvla.guard.key import load_key
    from guardvla.guard.plan import model_plan
    from guardvla.guard.protect import resolve_init
    from guardvla.guard.trigger import cotrain, trigger_scores
    from guardvla.guard.verify import query_frames
    from guardvla.guard.workflow import checkpoint, cotrain_inputs, key_dir, observed, run_dir, spec
    from guardvla.io import atomic_write_json
    from guardvla.models import from_pretrained
    from guardvla.training.pipeline import ensure_dataset

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="default")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--name", default=None)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--modules", default="head,featurizer,projector")
    p.add_argument("--out", default=str(RESULTS / "ablation.json"))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    cfg = resolve(args)
    progress = not args.no_progress
    if not (run_dir(cfg) / "demo.json").is_file():
        run_demo(cfg, progress=progress)
    init, _ = resolve_init(cfg, False)
    key = load_key(key_dir(cfg))  # the demo's key: its carrier, secret and trigger input for the queries
    roles = {m.name: m.role for m in model_plan(cfg.guard, cfg.seed)}
    negatives = cotrain_negatives(cfg)
    frames, plain = cotrain_inputs(cfg, ensure_dataset(cfg, progress=False), cfg.guard.owner_secret)
    out = Path(args.out)
    report = json.loads(out.read_text()) if out.is_file() else {}
    report.update(benchmark="ablation", command="python benchmarks/ablation.py " + " ".join(sys.argv[1:]),
                  run=str(run_dir(cfg)), positive="watermarked", negatives=negatives,
                  cotrain=cfg.guard.cotrain.to_dict(), machine={"cpu_count": os.cpu_count(), "torch": torch.__version__})
    runs = report.setdefault("runs", {})
    pos = from_pretrained(checkpoint(cfg, "watermarked", init))
    negs = [(from_pretrained(checkpoint(cfg, n, init)), "clean" if spec(cfg, n).mode == "clean" else "noise")
            for n in negatives]
    suspects = {n: from_pretrained(checkpoint(cfg, n, init)) for n in SCORED}
    queries = {n: query_frames(suspects[n], observed(cfg, n, init), key) for n in SCORED}
    for module in args.modules.split(","):
        for seed in [int(s) for s in args.seeds.split(",")]:
            tag = f"{module}-s{seed}"
            if tag in runs:
                continue
            cc = dataclasses.replace(cfg.guard.cotrain, trigger_module=module, seed=seed)
            t = time.time()
            p_t, h_c, rec = cotrain(pos, negs, frames, cc, progress=progress,
                                    contrast_frames=plain if cc.contrast else None)
            seconds = time.time() - t
            params = sum(x.numel() for m in (p_t, h_c) if m is not None for x in m.parameters())
            wic = {n: float(trigger_scores(suspects[n], p_t, h_c, queries[n], module=module).mean()) for n in SCORED}
            runs[tag] = {"module": module, "seed": seed, "trainable_params": params, "cotrain_seconds": seconds,
                         "wic": wic}
            print(f"[{tag}] {params:,} params, {seconds / 60:.1f} min: "
                  + ", ".join(f"{n} {w:.4f}" for n, w in wic.items()), flush=True)
            report["modules"] = summarize(runs, roles)
            atomic_write_json(out, report)
    report["modules"] = summarize(runs, roles)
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
