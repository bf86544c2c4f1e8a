"""Imprint probe: does V learn the keyed head's secret at a given carrier amplitude and imprint weight?

    python benchmarks/imprint_probe.py [--settings a2-w0.5,a2-w5,a4-w0.5,a8-w0.5]

For each setting (``a<amplitude>-w<weight>``) trains only the watermarked model of the causal plan with the
keyed-head imprint (runs/probe-<setting>, ~2 minutes each on 2 cores) and reports its final training loss and,
beside clean-1 (linked from the verification benchmark), the imprint score through V and the benign action L1
(benchmarks/causal.py, ``model_diagnostics``). Writes benchmarks/results/imprint_probe.json. This is how the
causal benchmark's carrier amplitude was chosen (docs/causal.md).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import causal as C  # noqa: E402
import verification as V  # noqa: E402

RESULTS = Path(__file__).parent / "results"
SETTINGS = ("a2-w0.5", "a2-w5", "a4-w0.5", "a8-w0.5")


def parse(setting: str) -> tuple[float, float]:
    a, w = setting.split("-")
    if not (a.startswith("a") and w.startswith("w")):
        raise SystemExit(f"setting {setting!r} must look like a<amplitude>-w<weight>, e.g. a4-w0.5")
    return float(a[1:]), float(w[1:])


def main() -> int:
    from guardvla.cli.common import add_run_args, resolve
    from guardvla.config import apply_overrides
    from guardvla.guard.protect import protect
    from guardvla.guard.workflow import run_dir
    from guardvla.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p)
    p.add_argument("--settings", default=",".join(SETTINGS))
    p.add_argument("--out", default=str(RESULTS / "imprint_probe.json"))
    args = p.parse_args()
    base = resolve(args)
    paper = apply_overrides(base, V.PLAN + args.overrides)
    out = Path(args.out)
    report = json.loads(out.read_text()) if out.is_file() else {"settings": {}}
    report["command"] = "python benchmarks/imprint_probe.py " + " ".join(sys.argv[1:])
    for setting in [s for s in args.settings.split(",") if s]:
        amplitude, weight = parse(setting)
        cfg = apply_overrides(base, V.PLAN + [f"name=probe-{setting}", "guard.imprint.method=keyed-head",
                                              f"guard.carrier_options=amplitude={amplitude:g}",
                                              f"guard.imprint.weight={weight:g}"] + args.overrides)
        C.link_plain_models(cfg, paper)
        protect(cfg, only=["watermarked"], progress=not args.no_progress)
        result = json.loads((run_dir(cfg) / "models" / "watermarked" / "result.json").read_text())
        diag = C.model_diagnostics(cfg, ["clean-1", "watermarked"])
        report["settings"][setting] = {"amplitude": amplitude, "weight": weight,
                                       "final_loss": result["final_loss"], "train_minutes": result["minutes"],
                                       "diagnostics": diag}
        print(setting, json.dumps(report["settings"][setting]), flush=True)
        atomic_write_json(out, report)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
