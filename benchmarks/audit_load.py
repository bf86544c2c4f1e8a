"""Bounded load on the audit server over loopback: concurrent verifier clients against `guardvla serve`.

    python benchmarks/audit_load.py [--clients 8] [--requests 100] [--batch 4] [--checkpoint CKPT]

Starts `guardvla serve` on a free port in a subprocess (the shipped task model by default), then runs --clients
threads, each with its own connection, each sending --requests requests that cycle act / vision / llm on batches
of --batch observations at the env's image size (the calls a remote verification makes). Counts every error
reply or failure, and writes requests/s and latency percentiles to benchmarks/results/audit_load.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
TOKEN = "load-benchmark-token-0123456789"


def _start_server(checkpoint: Path, token_file: Path, log: Path) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "guardvla.cli.main", "serve", "--model", str(checkpoint), "--port", "0",
           "--token-file", str(token_file), "--log", str(log)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while time.time() - t0 < 120:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited: {proc.stderr.read()}")
        if log.is_file():
            for line in log.read_text().splitlines():
                e = json.loads(line)
                if e.get("event") == "listening":
                    return proc, int(e["port"])
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not start within 120 s")


def _client(url: str, n: int, batch: int, side: int, seed: int, out: list, errors: list) -> None:
    from guardvla.audit.client import AuditClient

    g = np.random.default_rng(seed)
    images = g.integers(0, 256, (batch, 2, side, side, 3), dtype=np.uint8)
    proprio = g.normal(size=(batch, 4)).astype(np.float32)
    ins = ["close the drawer"] * batch
    try:
        c = AuditClient(url, TOKEN)
        tokens = c.call("info")["visual_tokens"]
        v = g.normal(size=(batch, *tokens)).astype(np.float32)
        calls = [("act", dict(images=images, proprio=proprio, instructions=ins)), ("vision", dict(images=images)),
                 ("llm", dict(visual_tokens=v, proprio=proprio, instructions=ins))]
        for i in range(n):
            method, args = calls[i % len(calls)]
            t0 = time.perf_counter()
            try:
                c.call(method, **args)
                out.append((method, 1000 * (time.perf_counter() - t0)))
            except Exception as e:  # an error reply or a dropped connection: counted, the run goes on
                errors.append(f"{method}: {e}")
        c.close()
    except Exception as e:
        errors.append(f"connect: {e}")


def main() -> int:
    from guardvla.precision import machine_record

    from guardvla.io import atomic_write_json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--requests", type=int, default=100, help="per client")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--image-side", type=int, default=None, help="default: the default preset's render size")
    ap.add_argument("--checkpoint", default=None, help="default: the shipped task model")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "audit_load.json"))
    args = ap.parse_args()
    if args.clients < 1 or args.requests < 1 or args.batch < 1:
        raise SystemExit("--clients, --requests and --batch must be >= 1")
    import guardvla.models
    from guardvla.presets import get_preset

    if args.image_side is None:
        args.image_side = get_preset("default").env.image_size

    ck = Path(args.checkpoint) if args.checkpoint else next(
        (Path(guardvla.models.__file__).parents[1] / "assets" / "task").glob("*/final"))
    with tempfile.TemporaryDirectory() as tmp:
        tok, log = Path(tmp) / "tokens", Path(tmp) / "server.jsonl"
        tok.write_text(f"load {TOKEN}\n")
        proc, port = _start_server(ck, tok, log)
        try:
            url = f"ws://127.0.0.1:{port}"
            lat: list = []
            errors: list = []
            threads = [threading.Thread(target=_client, args=(url, args.requests, args.batch, args.image_side, i,
                                                              lat, errors)) for i in range(args.clients)]
            t0 = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join(600)
            wall = time.perf_counter() - t0
        finally:
            proc.terminate()
            proc.wait(30)
        served = [json.loads(s) for s in log.read_text().splitlines()]
    ms = np.array([m for _, m in lat])
    per_method = {m: {"requests": int(sum(1 for k, _ in lat if k == m)),
                      "p50_ms": float(np.percentile([x for k, x in lat if k == m], 50)),
                      "p99_ms": float(np.percentile([x for k, x in lat if k == m], 99))}
                  for m in ("act", "vision", "llm") if any(k == m for k, _ in lat)}
    server_ms = np.array([e["ms"] for e in served if e.get("event") == "request" and e["ok"]])
    rec = {"benchmark": "audit_load", "command": " ".join(["python benchmarks/audit_load.py", *sys.argv[1:]]),
           "clients": args.clients, "requests": int(len(lat) + len(errors)), "errors": len(errors),
           "error_samples": errors[:5], "rps": float(len(lat) / wall), "wall_seconds": wall,
           "p50_ms": float(np.percentile(ms, 50)) if len(ms) else None,
           "p90_ms": float(np.percentile(ms, 90)) if len(ms) else None,
           "p99_ms": float(np.percentile(ms, 99)) if len(ms) else None,
           "max_ms": float(ms.max()) if len(ms) else None, "per_method": per_method,
           "server_p50_ms": float(np.percentile(server_ms, 50)) if len(server_ms) else None,
           "batch": args.batch, "image_side": args.image_side, "checkpoint": str(ck.relative_to(ROOT))
           if ck.is_relative_to(ROOT) else str(ck), "cpu_count": os.cpu_count(),
           "server_connections": sum(1 for e in served if e.get("event") == "connect"), "machine": machine_record()}
    atomic_write_json(Path(args.out), rec)
    print(json.dumps({k: rec[k] for k in ("clients", "requests", "errors", "rps", "p50_ms", "p99_ms")}))
    return 0 if not errors else 1


if __name__ == "__main__":
    sys.exit(main())
