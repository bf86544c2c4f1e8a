"""Bounded load on the audit server over loopback: concurrent verifier clients against `guardvla serve`.

    python benchmarks/audit_load.py [--clients 8] [--requests 100] [--batch 4] [--checkpoint CKPT] [--no-openpi]

The study is guardvla.experiments.audit_load (the shipped task model by default, --clients verifiers with a token
each), then the same against `guardvla serve --protocol openpi` (openpi's framing and its infer call). Writes
requests/s and latency percentiles of both to benchmarks/results/audit_load.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    from guardvla.experiments import audit_load as A
    from guardvla.io import atomic_write_json
    from guardvla.run.pipeline import shipped_task_checkpoint as task_checkpoint
    from guardvla.run.presets import get_preset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--requests", type=int, default=100, help="per client")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--image-side", type=int, default=None, help="default: the default preset's render size")
    ap.add_argument("--checkpoint", default=None, help="default: the shipped task model")
    ap.add_argument("--no-openpi", action="store_true", help="only our protocol (not openpi's framing beside it)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "audit_load.json"))
    args = ap.parse_args()
    if args.clients < 1 or args.requests < 1 or args.batch < 1:
        raise SystemExit("--clients, --requests and --batch must be >= 1")
    side = args.image_side or get_preset("default").env.image_size
    ck = Path(args.checkpoint) if args.checkpoint else task_checkpoint()
    command = " ".join(["python benchmarks/audit_load.py", *sys.argv[1:]])
    rec = A.run(ck, args.clients, args.requests, args.batch, side, ROOT, command=command)
    if not args.no_openpi:  # openpi's framing, measured beside ours on the same machine in the same call
        rec["openpi"] = A.run(ck, args.clients, args.requests, args.batch, side, ROOT, command, protocol="openpi")
    atomic_write_json(Path(args.out), rec)
    for x in (rec, rec.get("openpi") or {}):
        if x:
            print(json.dumps({k: x[k] for k in ("protocol", "clients", "requests", "errors", "rps", "p50_ms", "p99_ms")}))
    return 0 if not rec["errors"] and not (rec.get("openpi") or {}).get("errors") else 1


if __name__ == "__main__":
    sys.exit(main())
