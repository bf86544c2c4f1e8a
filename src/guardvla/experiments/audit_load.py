"""Bounded load on the audit server over loopback: concurrent verifier clients against `guardvla serve`
(``benchmarks/audit_load.py`` runs it).

``run`` starts `guardvla serve` on a free port in a subprocess, then runs ``clients`` threads, each a verifier of
its own (its own token, so the per-client limits apply to each) on its own connection, each sending ``requests``
requests that cycle act / vision / llm on batches of ``batch`` observations at the given image size (the calls a
remote verification makes). It counts every error reply or failure, and reports requests/s and latency
percentiles. With ``protocol="openpi"`` the server speaks openpi's framing (audit/openpi.py) and the cycle adds
openpi's own call, ``infer`` on one observation, beside the module calls in that framing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from guardvla.audit import openpi as O
from guardvla.audit.client import AuditClient
from guardvla.precision import machine_record

TOKEN = "load-benchmark-token-0123456789"


PROTOCOLS = ("guardvla", "openpi")


def _start_server(checkpoint: Path, token_file: Path, log: Path, protocol: str = "guardvla") -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "guardvla.cli.main", "serve", "--model", str(checkpoint), "--port", "0",
           "--token-file", str(token_file), "--log", str(log), "--protocol", protocol]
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


def _client(url: str, token: str, n: int, batch: int, side: int, seed: int, out: list, errors: list) -> None:
    g = np.random.default_rng(seed)
    images = g.integers(0, 256, (batch, 2, side, side, 3), dtype=np.uint8)
    proprio = g.normal(size=(batch, 4)).astype(np.float32)
    ins = ["close the drawer"] * batch
    try:
        c = AuditClient(url, token)
        tokens = c.call("info")["visual_tokens"]
        v = g.normal(size=(batch, *tokens)).astype(np.float32)
        calls = [("act", dict(images=images, proprio=proprio, instructions=ins)), ("vision", dict(images=images)),
                 ("llm", dict(visual_tokens=v, proprio=proprio, instructions=ins))]
        if c.openpi:  # openpi's own call: one observation, its action chunk back
            calls.append(("infer", {O.IMAGE: images[0, 0], O.WRIST: images[0, 1], O.STATE: proprio[0],
                                    O.PROMPT: ins[0]}))
        for i in range(n):
            method, args = calls[i % len(calls)]
            t0 = time.perf_counter()
            try:
                c.infer(args) if method == "infer" else c.call(method, **args)
                out.append((method, 1000 * (time.perf_counter() - t0)))
            except Exception as e:  # an error reply or a dropped connection: counted, the run goes on
                errors.append(f"{method}: {e}")
        c.close()
    except Exception as e:
        errors.append(f"connect: {e}")


def run(checkpoint: Path, clients: int, requests: int, batch: int, image_side: int, root: Path,
        command: str = "", protocol: str = "guardvla") -> dict:
    tokens = [f"{TOKEN}-{i}" for i in range(clients)]
    with tempfile.TemporaryDirectory() as tmp:
        tok, log = Path(tmp) / "tokens", Path(tmp) / "server.jsonl"
        tok.write_text("".join(f"verifier-{i} {t}\n" for i, t in enumerate(tokens)))
        proc, port = _start_server(checkpoint, tok, log, protocol)
        try:
            url = ("openpi+" if protocol == "openpi" else "") + f"ws://127.0.0.1:{port}"
            lat: list = []
            errors: list = []
            threads = [threading.Thread(target=_client, args=(url, tokens[i], requests, batch, image_side, i, lat,
                                                              errors)) for i in range(clients)]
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
                  for m in ("act", "vision", "llm", "infer") if any(k == m for k, _ in lat)}
    server_ms = np.array([e["ms"] for e in served if e.get("event") == "request" and e["ok"]])
    return {"benchmark": "audit_load", "command": command, "protocol": protocol,
            "clients": clients, "requests": int(len(lat) + len(errors)), "errors": len(errors),
            "error_samples": errors[:5], "rps": float(len(lat) / wall), "wall_seconds": wall,
            "p50_ms": float(np.percentile(ms, 50)) if len(ms) else None,
            "p90_ms": float(np.percentile(ms, 90)) if len(ms) else None,
            "p99_ms": float(np.percentile(ms, 99)) if len(ms) else None,
            "max_ms": float(ms.max()) if len(ms) else None, "per_method": per_method,
            "server_p50_ms": float(np.percentile(server_ms, 50)) if len(server_ms) else None,
            "batch": batch, "image_side": image_side, "checkpoint": str(checkpoint.relative_to(root))
            if checkpoint.is_relative_to(root) else str(checkpoint), "cpu_count": os.cpu_count(),
            "server_connections": sum(1 for e in served if e.get("event") == "connect"), "machine": machine_record()}


def _machine(r: dict) -> str:
    m = r.get("machine") or {}
    return f"{m.get('cpu', '?')} ({m.get('cpu_capability', '?')})" if m else "machine not recorded"


# --- tables -----------------------------------------------------------------------------------------------
def table(r: dict) -> str | None:
    """One row per protocol (ours; openpi's framing, measured beside it under ``openpi``), then each call."""
    runs = [r, *([r["openpi"]] if r.get("openpi") else [])]
    lines = ["| protocol | clients | requests | errors | requests/s | p50 ms | p90 ms | p99 ms | max ms |",
             "|---|---|---|---|---|---|---|---|---|"]
    for x in runs:
        lines.append(f"| {x.get('protocol', 'guardvla')} | {x['clients']} | {x['requests']} | {x['errors']} | "
                     f"{x['rps']:.1f} | {x['p50_ms']:.1f} | {x['p90_ms']:.1f} | {x['p99_ms']:.1f} | {x['max_ms']:.1f} |")
    lines += ["", "| protocol | call | requests | p50 ms | p99 ms |", "|---|---|---|---|---|"]
    for x in runs:
        for m, v in x["per_method"].items():
            lines.append(f"| {x.get('protocol', 'guardvla')} | `{m}` | {v['requests']} | {v['p50_ms']:.1f} | "
                         f"{v['p99_ms']:.1f} |")
    lines.append("")
    lines.append(f"Batches of {r['batch']} observations ({r['image_side']} px, two views; openpi's `infer`: one "
                 f"observation); {r['cpu_count']} CPU cores shared by the server and the clients. The server's one "
                 f"model thread answers one request at a time, about {1000 / r['rps']:.0f} ms each, so with "
                 f"{r['clients']} clients most of the latency is queueing (median from receipt to reply on the "
                 f"server {r['server_p50_ms']:.1f} ms). {_machine(r)}. `{r['command']}`")
    return "\n".join(lines)
