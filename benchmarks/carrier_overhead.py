"""Does embedding the secret on the fly slow training? Train steps/s with and without the carrier transform.

    python benchmarks/carrier_overhead.py [--steps 150] [--carrier stego-residual]

Runs the default preset's fine-tuning recipe for a few steps on the default dataset three times: clean,
owner's secret on both views, noise secrets on both views; writes benchmarks/results/carrier_overhead.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    from guardvla.precision import machine_record

    from guardvla.carriers import create_carrier
    from guardvla.carriers.secrets import eligible_noise_secrets, parse_message
    from guardvla.run.presets import PAPER_SECRET as OWNER_SECRET  # the paper's example message
    from guardvla.carriers.transform import SecretTransform
    from guardvla.io import atomic_write_json
    from guardvla.run.presets import get_preset
    from guardvla.run.pipeline import backend_corpus, ensure_dataset
    from guardvla.training.trainer import train

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--carrier", default="stego-residual")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "carrier_overhead.json"))
    args = ap.parse_args()
    cfg = get_preset("default")
    tcfg = dataclasses.replace(cfg.train, steps=args.steps, max_minutes=0.0, save_every=10**9, warmup_steps=10)
    dataset = ensure_dataset(cfg)
    carrier = create_carrier(args.carrier)
    owner = parse_message(OWNER_SECRET, carrier.cfg.message_bits)
    pool = eligible_noise_secrets(owner, 1)
    rows = []
    for mode in ("clean", "owner", "noise"):
        tmp = Path(tempfile.mkdtemp())
        try:
            t = SecretTransform(carrier, mode, owner, pool)
            res = train(tcfg, cfg.model, dataset, tmp, seed=0, corpus=backend_corpus("metaworld"),
                        batch_transform=None if mode == "clean" else t, progress=False)
            rows.append({"mode": mode, "steps": res.steps, "steps_per_second": res.steps_per_second})
            print(json.dumps(rows[-1]), flush=True)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    base = rows[0]["steps_per_second"]
    for r in rows:
        r["relative_to_clean"] = r["steps_per_second"] / base
    atomic_write_json(Path(args.out), {"benchmark": "carrier_overhead", "carrier": args.carrier,
                                       "command": "python benchmarks/carrier_overhead.py " + " ".join(sys.argv[1:]),
                                       "batch_size": tcfg.batch_size, "views": "both", "rows": rows,
                                       "machine": machine_record()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
