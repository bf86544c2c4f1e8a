"""Imprint probe: does V learn the keyed head's secret at a given carrier amplitude and imprint weight?

    python benchmarks/imprint_probe.py [--settings a2-w0.5,a2-w5,a4-w0.5,a8-w0.5]

For each setting (``a<amplitude>-w<weight>``, optionally ``-m<margin>`` for the hinge, ``-an<anchor>`` for the
feature anchor, ``-all`` to anchor every frame, ``-full`` for full-batch pairs: guard.imprint) trains only the
watermarked model of the causal plan with the keyed-head imprint (runs/probe-<setting>, 2-5 minutes each on 2
cores) and reports its final training loss and, beside clean-1 and clean-2 (trained in the verification run and
linked: their distance is the seed spread), the imprint score through V and the benign action L1
(benchmarks/causal.py, ``model_diagnostics``); with ``--sr`` also the benign-mode SR of clean-1 and the
watermarked model. Writes benchmarks/results/imprint_probe.json. This is how the causal benchmark's recipe was
chosen (docs/causal.md).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from guardvla.experiments import causal as C  # noqa: E402
from guardvla.experiments import verification as V  # noqa: E402

RESULTS = Path(__file__).parent / "results"
SETTINGS = ("a2-w0.5", "a2-w5", "a4-w0.5", "a8-w0.5")


def parse(setting: str) -> dict[str, float | str]:
    """'a8-w0.5[-m2][-an1][-all][-full]' -> {amplitude, weight, margin, anchor, anchor_on, pairs}."""
    out: dict[str, float | str] = {"amplitude": 2.0, "weight": 0.5, "margin": 0.0, "anchor": 0.0, "anchor_on": "plain",
                                       "pairs": "half"}
    names = {"a": "amplitude", "w": "weight", "m": "margin", "an": "anchor"}
    for tok in setting.split("-"):
        if tok in ("full", "all"):
            out["pairs" if tok == "full" else "anchor_on"] = tok
            continue
        key = "an" if tok.startswith("an") else tok[:1]
        try:
            out[names[key]] = float(tok[len(key):])
        except (KeyError, ValueError):
            raise SystemExit(f"setting {setting!r}: {tok!r} is not a<amplitude>, w<weight>, m<margin>, "
                             f"an<anchor>, all or full (e.g. a8-w0.5-an1)") from None
    return out


def overrides(p: dict) -> list[str]:
    return [f"guard.carrier_options=amplitude={p['amplitude']:g}", f"guard.imprint.weight={p['weight']:g}",
            f"guard.imprint.margin={p['margin']:g}", f"guard.imprint.anchor={p['anchor']:g}",
            f"guard.imprint.pairs={p['pairs']}", f"guard.imprint.anchor_on={p['anchor_on']}"]


def main() -> int:
    from guardvla.precision import machine_record

    from guardvla.cli.common import add_run_args, resolve
    from guardvla.config import apply_overrides
    from guardvla.run.pipeline import resolve_init
    from guardvla.stages.protect import protect
    from guardvla.stages.method import observed, run_dir
    from guardvla.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p, default_preset="paper")
    p.add_argument("--settings", default=",".join(SETTINGS),
                   help="comma-separated a<amplitude>-w<weight>[-m<margin>][-an<anchor>][-full]")
    p.add_argument("--sr", action="store_true", help="also run clean-1 and the watermarked model in benign mode")
    p.add_argument("--out", default=str(RESULTS / "imprint_probe.json"))
    args = p.parse_args()
    base = resolve(args)
    paper = apply_overrides(base, V.PLAN + args.overrides)
    out = Path(args.out)
    report = json.loads(out.read_text()) if out.is_file() else {"settings": {}}
    report["command"] = "python benchmarks/imprint_probe.py " + " ".join(sys.argv[1:])
    report["machine"] = machine_record()
    for setting in [s for s in args.settings.split(",") if s]:
        params = parse(setting)
        cfg = apply_overrides(base, V.PLAN + [f"name=probe-{setting}", "guard.imprint.method=keyed-head"]
                              + overrides(params) + args.overrides)
        protect(paper, only=["clean-1", "clean-2"], progress=not args.no_progress)  # the seed spread's reference
        C.link_plain_models(cfg, paper)
        protect(cfg, only=["watermarked"], progress=not args.no_progress)
        result = json.loads((run_dir(cfg) / "models" / "watermarked" / "result.json").read_text())
        diag = C.model_diagnostics(cfg, ["clean-1", "clean-2", "watermarked"])
        row = {**params, "final_loss": result["final_loss"], "train_minutes": result["minutes"],
               "diagnostics": diag, "command": report["command"]}
        if args.sr:
            init, _ = resolve_init(cfg, False)
            row["sr"] = {n: observed(cfg, n, init).sr["sr"] for n in ("clean-1", "watermarked")}
            row["rollouts_per_task"] = cfg.guard.verify.episodes_per_task
        report["settings"][setting] = row
        print(setting, json.dumps(row), flush=True)
        atomic_write_json(out, report)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
