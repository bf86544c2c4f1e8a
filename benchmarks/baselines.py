"""Conventional baselines against GuardVLA (the paper's Table 8): fingerprinting and adversarial examples.

    python benchmarks/baselines.py [--preset paper] [--queries 128] [--option fingerprint:eps=0.05 ...]
                                   [--robustness benchmarks/results/robustness_baselines.json]

Both baselines (guardvla/baselines/) are built on the released watermarked model of the demo run
(runs/<preset>, made by ``guardvla demo`` if missing) and score every model of the demo's plan plus the
post-release attacks of a robustness results file (--robustness, made on the same demo run) whose seed-0
models are in runs/<preset>/attacks (post fine-tuning and the others). GuardVLA's WIC and decision for the
same models come from their verification records; an attack's innocent control (its source is not the
watermarked model) counts among the innocent models. A
baseline "claims" a suspect when its score exceeds every null model's (the models calibration uses), the
same references GuardVLA's tau_wic comes from. Writes benchmarks/results/baselines.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
ROBUSTNESS = RESULTS / "robustness.json"
def main() -> int:
    from guardvla.baselines import available_baselines, create_baseline, query_frames
    from guardvla.experiments.baselines import INNOCENT_ROLES, suspects
    from guardvla.cli.common import resolve
    from guardvla.stages.demo import run_demo
    from guardvla.precision import machine_record
    from guardvla.stages.method import run_dir
    from guardvla.io import atomic_write_json
    from guardvla.models import from_pretrained
    from guardvla.run.pipeline import ensure_dataset

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--name", default=None)
    p.add_argument("--queries", type=int, default=128)
    p.add_argument("--option", action="append", default=[], help="BASELINE:FIELD=VALUE")
    p.add_argument("--robustness", default=str(ROBUSTNESS), help="the robustness results file of the attacked models")
    p.add_argument("--out", default=str(RESULTS / "baselines.json"))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    cfg = resolve(args)
    t0 = time.time()
    if not (run_dir(cfg) / "demo.json").is_file():
        run_demo(cfg, progress=not args.no_progress)
    rows = suspects(cfg, Path(args.robustness))
    protected = next(r for r in rows if r["role"] == "watermarked")
    craft, score = query_frames(ensure_dataset(cfg, progress=False), args.queries, cfg.seed, cfg.model.chunk_size)
    options: dict[str, list[str]] = {}
    for o in args.option:
        name, sep, kv = o.partition(":")
        options.setdefault(name, []).append(kv)
    report = {"benchmark": "baselines", "command": "python benchmarks/baselines.py " + " ".join(sys.argv[1:]),
              "run": str(run_dir(cfg)), "robustness": args.robustness, "protected": protected["name"],
              "queries": args.queries,
              "machine": machine_record(), "baselines": {}}
    models = {r["name"]: from_pretrained(r["checkpoint"]) for r in rows}  # loaded once, scored by every baseline
    for name in available_baselines():
        b = create_baseline(name, [f"queries={args.queries}", f"seed={cfg.seed}"] + options.get(name, []))
        t = time.time()
        b.build(models[protected["name"]], craft, score)
        build_s = time.time() - t
        for r in rows:
            r.setdefault("baselines", {})[name] = b.score(models[r["name"]])
        nulls = [r["baselines"][name][b.metric] for r in rows if r["role"].startswith("null-")]
        bar = max(nulls)
        for r in rows:
            r["baselines"][name]["claims"] = bool(r["baselines"][name][b.metric] > bar)
        innocent = [r["baselines"][name][b.metric] for r in rows if r["role"] in INNOCENT_ROLES]
        report["baselines"][name] = {"metric": b.metric, "config": b.cfg.to_dict(), "build_seconds": build_s,
                                     "null_max": bar, "innocent_max": max(innocent),
                                     "watermarked": protected["baselines"][name][b.metric],
                                     "false_claims": [r["name"] for r in rows if r["role"] in INNOCENT_ROLES
                                                      and r["baselines"][name]["claims"]],
                                     "missed": [r["name"] for r in rows if r["role"] == "attacked"
                                                and r["guardvla"]["decision"] == "COPY"
                                                and not r["baselines"][name]["claims"]]}
        print(f"[{name}] " + json.dumps({k: v for k, v in report["baselines"][name].items() if k != "config"}),
              flush=True)
    report["guardvla"] = {"false_claims": [r["name"] for r in rows if r["role"] in INNOCENT_ROLES
                                           and r["guardvla"]["decision"] == "COPY"]}
    report["models"] = rows
    report["minutes"] = (time.time() - t0) / 60
    atomic_write_json(Path(args.out), report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
