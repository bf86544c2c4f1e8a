"""The GPU path: GuardVLA at sizes the CPU does not allow, with the card and the timings recorded.

    python benchmarks/gpu_scale.py [--presets adapter-paper-size,pi-paper-size,oft-paper-size] [--steps 30]
                                   [--demo-minutes 6] [--smoke]

The study is guardvla.experiments.gpu_scale. Part 1, per paper-size preset (presets.py: the three families at the paper's sizes, LoRA rank 32, bf16,
gradient checkpointing): the model built on the device, ``--steps`` steps of its training recipe on the embedded
default's demonstrations (views resized to 224 px), co-training steps of P_t and H_c on two frozen copies, and
trigger-mode scoring; steps per second and peak memory of each.

Part 2, end to end: ``guardvla demo`` on a mid-size oft-compact (fused DINOv2 + SigLIP at 224 px, a 1024-wide
8-layer Llama; about 190M parameters, beyond what 2 CPU cores train) with a reduced plan and recipe, on the
Meta-World suite: protect, co-train, calibrate, verify, with the demo's own timings.

Writes benchmarks/results/gpu_scale.json (device name, torch and CUDA versions, every timing). ``--smoke`` runs
both parts at the smoke preset's sizes (a CPU path check, not a result; written to /tmp unless --out is given).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"

def main() -> int:
    import torch

    from guardvla.experiments.gpu_scale import demo, device_info, throughput
    from guardvla.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", default="adapter-paper-size,pi-paper-size,oft-paper-size")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--skip-demo", action="store_true")
    p.add_argument("--smoke", action="store_true")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    out = Path(args.out or ("/tmp/gpu_scale_smoke.json" if args.smoke else RESULTS / "gpu_scale.json"))
    report = json.loads(out.read_text()) if out.is_file() else {}
    report.update(benchmark="gpu_scale", command="python benchmarks/gpu_scale.py " + " ".join(sys.argv[1:]),
                  machine=device_info())
    rows = {r["preset"]: r for r in report.get("throughput", [])}
    for preset in args.presets.split(","):
        try:
            rows[preset] = throughput(preset, args.steps, args.smoke)
        except torch.cuda.OutOfMemoryError as e:  # recorded, not hidden: the next preset still runs
            rows[preset] = {"preset": preset, "error": f"out of memory: {str(e).splitlines()[0]}"}
        torch.cuda.empty_cache() if torch.cuda.is_available() else None
        print(json.dumps(rows[preset]), flush=True)
        report["throughput"] = list(rows.values())
        atomic_write_json(out, report)
    if not args.skip_demo:
        report["demo"] = demo(args.smoke)
        atomic_write_json(out, report)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
