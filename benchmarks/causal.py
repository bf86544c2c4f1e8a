"""Causal-watermark benchmark: the paper's recipe against the keyed-head imprint (guard.imprint), same plan.

    python benchmarks/causal.py [--set KEY=VALUE ...] [--variants paper,keyed-head]

Variant ``paper`` is the verification benchmark's run (runs/verification) under its default detector. Variant
``keyed-head`` is the same plan with ``guard.imprint.method=keyed-head`` in runs/causal: the models without a
fixed secret (clean, noise, their null and held-out copies, placebo, base) are the very same models, linked from
runs/verification (trained there first if missing); the models with a fixed secret (watermarked,
heldout-watermarked, other-owner, every decoy) are trained again with their own keyed head. Each variant's
detectors are co-trained, calibrated on the null models and applied to every model, as in verification.py. For
every model it also reports the imprint score through V alone (guard/imprint.py) and how far its benign actions on
ordinary frames are from the data and from clean-1. Writes benchmarks/results/causal.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from guardvla.experiments.causal import VARIANTS, benign_actions, run_variant  # noqa: E402

RESULTS = Path(__file__).parent / "results"

def main() -> int:
    from guardvla.precision import machine_record


    from guardvla.cli.common import add_run_args

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p, default_preset="paper")
    p.add_argument("--out", default=str(RESULTS / "causal.json"))
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--detectors", default="", help="comma-separated detector labels (the default one always runs)")
    args = p.parse_args()
    from guardvla.cli.common import resolve

    base = (resolve(args), list(args.overrides))
    out = Path(args.out)
    report = json.loads(out.read_text()) if out.is_file() else {}
    report.update(benchmark="causal", command="python benchmarks/causal.py " + " ".join(sys.argv[1:]),
                  machine=machine_record())
    report.setdefault("variants", {})
    from guardvla.io import atomic_write_json

    for name in [v for v in args.variants.split(",") if v]:
        def save(result, name=name):
            report["variants"][name] = result
            for res in report["variants"].values():  # derived from each variant's stored diagnostics
                res["benign_actions"] = benign_actions(res)
            atomic_write_json(out, report)

        run_variant(name, base, not args.no_progress, save, [d for d in args.detectors.split(",") if d])
    return 0


if __name__ == "__main__":
    sys.exit(main())
