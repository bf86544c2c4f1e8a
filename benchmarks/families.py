"""SR and WIC of the clean, watermarked and noise models of every compact family on the embedded default.

    python benchmarks/families.py [--families oft-compact,adapter-compact,pi-compact] [--set FIELD=VALUE ...]

Each family runs ``guardvla demo`` with its preset (oft-compact: ``default``; the others: the preset of their
name, docs/families.md): base and task model, safe fine-tuning of the plan's models, co-training, calibration and
verification. Demos resume, so a stopped run continues where it was and finished families are read back.
Writes benchmarks/results/families.json (field ``families``: one row per family and model, with ``family``,
``role``, ``sr``, ``wic``, ``decision``) after every family.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
PRESET = {"oft-compact": "paper", "adapter-compact": "adapter-compact", "pi-compact": "pi-compact"}
ROLES = ("watermarked", "clean", "noise", "null-clean", "null-noise", "heldout-clean", "other-owner", "decoy", "base")


def main() -> int:
    from guardvla.precision import machine_record

    import json

    from guardvla.config import apply_overrides
    from guardvla.guard.demo import run_demo
    from guardvla.guard.workflow import run_dir
    from guardvla.io import atomic_write_json
    from guardvla.presets import get_preset

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--families", default=",".join(PRESET))
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--smoke", action="store_true",
                   help="path check: the smoke preset with each family's model (tiny, seconds; not a result)")
    p.add_argument("--out", default=str(RESULTS / "families.json"))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    families = args.families.split(",")
    unknown = [f for f in families if f not in PRESET]
    if unknown:
        raise SystemExit(f"unknown families {unknown}; families: {', '.join(PRESET)}")
    out = Path(args.out)
    report = json.loads(out.read_text()) if out.is_file() else {}
    report.update(benchmark="families", command="python benchmarks/families.py " + " ".join(sys.argv[1:]),
                  machine=machine_record())
    done = {r["family"]: r for r in report.get("runs", [])}
    for family in families:
        if args.smoke:
            cfg = apply_overrides(get_preset("smoke"), [f"model.family={family}", f"name=smoke-{family}"]
                                  + args.overrides)
        else:
            cfg = apply_overrides(get_preset(PRESET[family]), args.overrides)
        t0 = time.time()
        demo = run_demo(cfg, progress=not args.no_progress)
        minutes = (time.time() - t0) / 60
        rows = [{"family": family, "name": m["name"], "role": m["role"], "sr": m["sr"], "wic": m["wic"],
                 "decision": m["decision"]} for m in demo["models"] if m["role"] in ROLES]
        done[family] = {"family": family, "preset": PRESET[family], "run": str(run_dir(cfg)),
                        "parameters": parameter_count(cfg), "tau_sr": demo["tau_sr"], "tau_wic": demo["tau_wic"],
                        "carrier": cfg.guard.carrier, "timings": demo.get("timings"),
                        "training_minutes": training_minutes(cfg),
                        "minutes_this_call": minutes,
                        "rows": rows}
        print(f"[{family}] " + ", ".join(f"{r['name']} SR {r['sr']:.2f} WIC {r['wic']:.4f} {r['decision']}"
                                         for r in rows), flush=True)
        report["runs"] = [done[f] for f in PRESET if f in done]
        report["families"] = [r for run in report["runs"] for r in run["rows"]]
        atomic_write_json(out, report)
    return 0


def training_minutes(cfg) -> dict:
    """Minutes of the trainings behind a family's demo, each summed over its resumed runs (read from protect.json
    and the cache, so a family read back reports what its trainings cost when they ran): the base pretraining,
    the task model (the variants' start, ``guard.init=task``) and the variants' safe fine-tunes together."""
    import json

    from guardvla.training.pipeline import ensure_base, run_dir

    protect = json.loads((run_dir(cfg) / "protect.json").read_text())
    init, base, task = protect["init"], {}, {}  # init: the variants' start and what it cost
    if init["init"] == "base":
        base = init
    elif init["init"] == "task":
        task, base = init, ensure_base(cfg, progress=False)[1]  # cached by the demo: read back, not trained
    variants = [m for m in protect["models"] if m["role"] != "base"]  # the base role is the base model, untrained
    return {"base": base.get("train_minutes"), "task_model": task.get("train_minutes"),
            "variants": sum(m["minutes"] for m in variants), "variant_count": len(variants),
            "shipped": [n for n, rec in (("base", base), ("task_model", task)) if rec.get("shipped")]}


def parameter_count(cfg) -> int:
    from guardvla.models import create_model

    return sum(p.numel() for p in create_model(cfg.model, ["x"]).parameters())


if __name__ == "__main__":
    sys.exit(main())
