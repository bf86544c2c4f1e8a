"""The audit server the suspect's provider runs: ``guardvla serve --model CKPT``.

Transport: websockets with msgpack-encoded arrays after openpi's policy-server convention (a long-lived connection
per client, binary frames, one reply per request) in our framing (audit/protocol.py), or with ``protocol="openpi"``
in openpi's own (audit/openpi.py: an unmodified openpi-client gets actions, and the module calls travel in the same
framing). It exposes the four calls of :mod:`guardvla.audit.suspect` and nothing else: no weights, no data, no
config beyond the interface fingerprint.

Guards, each answered with an error reply while the server keeps serving:
- authentication: ``Authorization: Bearer <token>`` checked before the websocket upgrade (HTTP 401 otherwise);
  tokens come from a token file (``name token`` per line) and the name identifies the client in logs and limits;
  a duplicated header is a 400; at most ``max_connections`` open connections (``max_connections_per_client`` per
  client), more get HTTP 503;
- memory: a frame over ``max_request_bytes`` is refused by the websocket layer before it is read (close code 1009),
  and a connection buffers at most ``max_queue`` frames;
- content: msgpack map, known method, arrays of the expected dtype and shape, batch <= ``max_batch``, floats
  finite after the cast to float32;
- rate: a token bucket per client (``rate`` requests/s, ``burst``) -> ``rate_limited``;
- work: one model thread; at most ``max_pending`` requests wait for it (more get ``busy``); a request over
  ``request_timeout_s`` gets ``timeout`` and its work is cancelled (queued work is dropped, running work stops at
  its next sub-batch of ``work_chunk``); ``info`` is answered without the model thread, so it answers while the
  model is busy; an idle connection is closed after ``idle_timeout_s``.
Client strings (ids, methods) are echoed only when short (an id: an integer or a string of at most 64
characters). Every request is logged as one JSON line (client, method, batch, bytes, ms, ok, error code).
"""

from __future__ import annotations

import asyncio
import hmac
import http
import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from guardvla import constants as K
from guardvla.audit import openpi as O
from guardvla.audit import protocol as P
from guardvla.audit.suspect import LocalSuspect
from guardvla.config import Config, GuardVLAError
from guardvla.io import readable
from guardvla.models import from_pretrained

log = logging.getLogger("guardvla.audit")
PROTOCOLS = ("guardvla", "openpi")
AUTH_SCHEMES = ("Bearer ", "Api-Key ")
"""Our clients send a bearer token, openpi-client its api_key as ``Api-Key``: the same tokens either way."""


@dataclass(frozen=True)
class ServerConfig(Config):
    host: str = "127.0.0.1"
    port: int = 8765  # 0: any free port
    max_request_bytes: int = 32 * 2**20
    max_batch: int = 256
    max_image_side: int = 1024
    max_instruction_chars: int = 512
    rate: float = 200.0  # requests per second per client (token bucket refill)
    burst: int = 400
    request_timeout_s: float = 120.0
    idle_timeout_s: float = 600.0
    threads: int = 1  # torch threads `guardvla serve` sets (1: the same as local rollout workers)
    max_connections: int = 16
    max_connections_per_client: int = 4
    max_queue: int = 2  # frames a connection buffers before reading stops
    max_pending: int = 8  # requests waiting for the model thread, all clients together
    work_chunk: int = 32  # the sub-batch between two checks for cancellation
    protocol: str = "guardvla"  # or "openpi": openpi's framing, metadata on connect, infer (audit/openpi.py)

    def validate(self) -> None:
        self._check(0 <= self.port <= 65535, "port", "must be in [0, 65535]")
        for f in ("max_request_bytes", "max_batch", "max_image_side", "max_instruction_chars", "burst", "threads",
                  "max_connections", "max_connections_per_client", "max_queue", "max_pending", "work_chunk"):
            self._check(getattr(self, f) >= 1, f, "must be >= 1")
        for f in ("rate", "request_timeout_s", "idle_timeout_s"):
            self._check(getattr(self, f) > 0, f, "must be > 0")
        self._check(self.protocol in PROTOCOLS, "protocol", f"must be one of {', '.join(PROTOCOLS)}")


def read_tokens(path: str | Path) -> dict[str, str]:
    """Token file: one ``client-name token`` per line (``#`` comments); returns token -> client name."""
    p = Path(path)
    if not p.is_file():
        raise GuardVLAError(f"token file not found: {p}")

    with readable(f"token file {p}"):
        text = p.read_text(encoding="utf-8")
    tokens: dict[str, str] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2 or len(parts[1]) < 16:
            raise GuardVLAError(f"{p}:{n}: expected 'client-name token' with a token of at least 16 characters")
        tokens[parts[1]] = parts[0]
    if not tokens:
        raise GuardVLAError(f"token file {p} holds no tokens")
    return tokens


class TokenBucket:
    def __init__(self, rate: float, burst: int):
        self.rate, self.burst, self.level, self.t = rate, burst, float(burst), time.monotonic()

    def take(self) -> bool:
        now = time.monotonic()
        self.level = min(self.burst, self.level + (now - self.t) * self.rate)
        self.t = now
        if self.level < 1.0:
            return False
        self.level -= 1.0
        return True


class AuditService:
    """The calls on a local model, with every argument checked first (a ProtocolError names the field)."""

    METHODS = ("info", "act", "vision", "llm", "act_tokens")

    def __init__(self, suspect: LocalSuspect, cfg: ServerConfig):
        self.suspect, self.cfg = suspect, cfg
        self.arch = suspect.architecture()
        self.tokens_shape = suspect.visual_token_shape()

    def info(self, args: dict) -> dict[str, Any]:
        m = self.suspect.model
        return {"protocol": P.VERSION, "architecture": self.arch, "views": len(K.IMAGE_KEYS),
                "reads_views": self.suspect.reads_views(),
                "image_size": m.cfg.image_size, "chunk_size": m.cfg.chunk_size, "action_dim": K.ACTION_DIM,
                "proprio_dim": K.PROPRIO_DIM, "visual_tokens": list(self.tokens_shape), "max_batch": self.cfg.max_batch,
                "max_request_bytes": self.cfg.max_request_bytes}

    # --- argument checks ----------------------------------------------------------------------------------------
    def _array(self, args: dict, name: str, kinds: str) -> np.ndarray:
        a = args.get(name)
        if not isinstance(a, np.ndarray):
            raise P.ProtocolError(f"args.{name}: missing or not an array")
        if a.dtype.kind not in kinds:
            raise P.ProtocolError(f"args.{name}: dtype {a.dtype.name} not accepted")
        return a

    def _batch(self, b: int, name: str) -> None:
        if not 1 <= b <= self.cfg.max_batch:
            raise P.ProtocolError(f"args.{name}: batch of {b} outside [1, {self.cfg.max_batch}]")

    def _images(self, args: dict) -> np.ndarray:
        a = self._array(args, "images", "u")
        if a.dtype != np.uint8 or a.ndim != 5 or a.shape[1] != len(K.IMAGE_KEYS) or a.shape[4] != 3:
            raise P.ProtocolError(f"args.images: expected uint8 (B, {len(K.IMAGE_KEYS)}, H, W, 3), got "
                                  f"{a.dtype.name} {list(a.shape)}")
        self._batch(a.shape[0], "images")
        s = self.cfg.max_image_side
        if not (8 <= a.shape[2] <= s and 8 <= a.shape[3] <= s):
            raise P.ProtocolError(f"args.images: sides {a.shape[2]}x{a.shape[3]} outside [8, {s}]")
        return a

    def _text(self, args: dict, b: int) -> tuple[np.ndarray, list[str]]:
        p = self._array(args, "proprio", "f")
        if p.shape != (b, K.PROPRIO_DIM):
            raise P.ProtocolError(f"args.proprio: expected ({b}, {K.PROPRIO_DIM}), got {list(p.shape)}")
        ins = args.get("instructions")
        if not isinstance(ins, list) or len(ins) != b or not all(isinstance(s, str) for s in ins):
            raise P.ProtocolError(f"args.instructions: expected a list of {b} strings")
        if any(len(s) > self.cfg.max_instruction_chars for s in ins):
            raise P.ProtocolError(f"args.instructions: longer than {self.cfg.max_instruction_chars} characters")
        return _float32(p, "proprio"), ins

    # --- the calls ----------------------------------------------------------------------------------------------
    def act(self, args: dict, cancel: threading.Event) -> dict[str, Any]:
        images = self._images(args)
        p, ins = self._text(args, images.shape[0])
        return {"actions": np.concatenate(self._chunks(cancel, len(images),
                                                       lambda sl: self.suspect.act(images[sl], p[sl], ins[sl])))}

    def vision(self, args: dict, cancel: threading.Event) -> dict[str, Any]:
        images = self._images(args)
        return {"features": np.concatenate(self._chunks(cancel, len(images),
                                                        lambda sl: self.suspect.vision(images[sl]).numpy()))}

    def _tokens(self, args: dict) -> tuple[torch.Tensor, np.ndarray, list[str]]:
        v = self._array(args, "visual_tokens", "f")
        n, d = self.tokens_shape
        if v.ndim != 3 or v.shape[1:] != (n, d):
            raise P.ProtocolError(f"args.visual_tokens: expected (B, {n}, {d}), got {list(v.shape)}")
        self._batch(v.shape[0], "visual_tokens")
        p, ins = self._text(args, v.shape[0])
        return torch.from_numpy(_float32(v, "visual_tokens")), p, ins

    def act_tokens(self, args: dict, cancel: threading.Event) -> dict[str, Any]:
        v, p, ins = self._tokens(args)
        return {"actions": np.concatenate(self._chunks(cancel, len(v),
                                                       lambda sl: self.suspect.act_tokens(v[sl], p[sl], ins[sl])))}

    def llm(self, args: dict, cancel: threading.Event) -> dict[str, Any]:
        v, p, ins = self._tokens(args)
        outs = self._chunks(cancel, len(v), lambda sl: self.suspect.llm(v[sl], p[sl], ins[sl]))
        return {"last_hidden": np.concatenate([o.last.numpy() for o in outs]),
                "attention_mask": np.concatenate([o.attention_mask.numpy() for o in outs]).astype(np.int64),
                "segments": {k: [s.start, s.stop] for k, s in outs[0].segments.items()}}

    def _chunks(self, cancel: threading.Event, n: int, fn: Callable[[slice], Any]) -> list:
        """``fn`` over sub-batches of ``work_chunk``, stopping (Cancelled) as soon as ``cancel`` is set."""
        parts = []
        for s in range(0, n, self.cfg.work_chunk):
            if cancel.is_set():
                raise Cancelled()
            parts.append(fn(slice(s, s + self.cfg.work_chunk)))
        return parts

    def call(self, method: Any, args: Any, cancel: threading.Event | None = None) -> dict[str, Any]:
        if method not in self.METHODS:
            raise P.ProtocolError(f"unknown method {P.short(method)} (one of {', '.join(self.METHODS)})",
                                  "unknown_method")
        if not isinstance(args, dict):
            raise P.ProtocolError("args must be a map")
        if method == "info":
            return self.info(args)
        return getattr(self, method)(args, cancel or threading.Event())


class Cancelled(Exception):
    """The request's work was cancelled (it timed out)."""


def _float32(a: np.ndarray, name: str) -> np.ndarray:
    """``a`` as float32, refused when a value is not finite there (1e300 is finite as float64, not as float32)."""
    with np.errstate(over="ignore"):
        out = a.astype(np.float32)
    if not np.isfinite(out).all():
        raise P.ProtocolError(f"args.{name}: a value is NaN, infinite or beyond float32's range", "non_finite")
    return out


def _batch(args: Any) -> int | None:
    """The batch of a call's arguments (its first array's leading size), for the request log."""
    if not isinstance(args, dict):
        return None
    return next((int(v.shape[0]) for v in args.values() if isinstance(v, np.ndarray) and v.ndim), None)


def _echo_id(rid: Any) -> int | str | None:
    """The request id echoed in the reply and the log: an integer, or a string of at most 64 characters."""
    if isinstance(rid, bool):
        return None
    if isinstance(rid, int) and -2**63 <= rid < 2**63:
        return rid
    if isinstance(rid, str) and len(rid) <= 64:
        return rid
    return None


class AuditServer:
    """The websocket front of an :class:`AuditService`; ``serve_forever`` (CLI) or ``start``/``stop`` (tests)."""

    def __init__(self, service: AuditService, tokens: dict[str, str], cfg: ServerConfig,
                 log_event: Callable[[dict], None] | None = None):
        self.service, self.tokens, self.cfg = service, tokens, cfg
        self.log_event = log_event or (lambda e: log.info(json.dumps(e)))
        self.buckets: dict[str, TokenBucket] = {}
        self.open: dict[str, int] = {}  # open connections per client
        self.pending = 0  # requests submitted to the model thread and not yet finished
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="guardvla-model")
        self.port: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None

    def _client(self, request) -> str | None:
        auths = request.headers.get_all("Authorization")
        if len(auths) != 1:
            return None
        token = next((auths[0][len(s):] for s in AUTH_SCHEMES if auths[0].startswith(s)), "")
        for t, name in self.tokens.items():
            if hmac.compare_digest(t.encode(), token.encode()):
                return name
        return None

    def _process_request(self, connection, request):
        if len(request.headers.get_all("Authorization")) > 1:
            return connection.respond(http.HTTPStatus.BAD_REQUEST, "one Authorization header, not several\n")
        name = self._client(request)
        if name is None:
            self.log_event({"event": "rejected", "peer": str(connection.remote_address), "reason": "unauthenticated"})
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or invalid bearer token\n")
        if sum(self.open.values()) >= self.cfg.max_connections or \
                self.open.get(name, 0) >= self.cfg.max_connections_per_client:
            self.log_event({"event": "rejected", "client": name, "reason": "too_many_connections"})
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "too many open connections\n")
        connection.client_name = name
        return None

    async def _run(self, loop, method: Any, args: Any) -> dict[str, Any]:
        """The call on the model thread, bounded: ``busy`` when max_pending requests already wait, ``timeout``
        (and the work cancelled) past request_timeout_s; ``info`` on the event loop, never queued."""
        if method == "info":
            return self.service.call(method, args)
        if self.pending >= self.cfg.max_pending:
            raise P.ProtocolError(f"{self.pending} requests are already waiting for the model: try again",
                                  "busy")
        cancel = threading.Event()
        self.pending += 1
        fut = loop.run_in_executor(self.pool, self.service.call, method, args, cancel)
        try:
            return await asyncio.wait_for(asyncio.shield(fut), self.cfg.request_timeout_s)
        except asyncio.TimeoutError:
            cancel.set()
            raise P.ProtocolError(f"request took longer than {self.cfg.request_timeout_s:g} s", "timeout") from None
        except Cancelled:
            raise P.ProtocolError("request cancelled", "timeout") from None
        finally:
            fut.add_done_callback(self._done)

    async def _openpi(self, loop, method: Any, rid: Any, args: dict) -> bytes:
        """The reply to one openpi frame: an observation is ``infer`` (the ``act`` call on a batch of one, its
        chunk back as ``actions``); a map naming ``guardvla/method`` is that call."""
        if method == "infer":
            t0 = time.perf_counter()
            res = await self._run(loop, "act", O.observation_args(args))
            return O.pack({"actions": res["actions"][0],
                           "server_timing": {"infer_ms": 1000 * (time.perf_counter() - t0)}})
        return O.pack({O.ID: rid, "ok": True, "result": await self._run(loop, method, args)})

    def _done(self, fut) -> None:
        self.pending -= 1
        if not fut.cancelled():
            fut.exception()  # retrieved: the reply already went out (a timeout), nothing more to say

    async def _handle(self, connection) -> None:
        import websockets

        name = getattr(connection, "client_name", "?")
        self.open[name] = self.open.get(name, 0) + 1  # counted here (the event loop's thread: no lock needed)
        bucket = self.buckets.setdefault(name, TokenBucket(self.cfg.rate, self.cfg.burst))
        self.log_event({"event": "connect", "client": name, "peer": str(connection.remote_address)})
        loop = asyncio.get_running_loop()
        openpi = self.cfg.protocol == "openpi"
        try:
            if openpi:  # openpi's clients wait for the server's metadata first
                await connection.send(O.pack({**self.service.info({}), O.METHODS_FIELD: list(AuditService.METHODS)}))
            while True:
                try:
                    data = await asyncio.wait_for(connection.recv(), self.cfg.idle_timeout_s)
                except asyncio.TimeoutError:
                    await connection.close(1000, "idle timeout")
                    break
                t0 = time.perf_counter()
                rid, method, code, msg, batch = None, None, None, "", None
                try:
                    if len(data) > self.cfg.max_request_bytes:
                        raise P.ProtocolError(f"request of {len(data)} bytes exceeds the limit of "
                                              f"{self.cfg.max_request_bytes}", "too_large")
                    if not bucket.take():
                        raise P.ProtocolError(f"rate limit of {self.cfg.rate:g} requests/s exceeded", "rate_limited")
                    if openpi:
                        args = O.unpack(data)
                        method, rid = args.pop(O.METHOD, "infer"), _echo_id(args.pop(O.ID, None))
                        method = method if isinstance(method, str) else P.short(method)
                        batch = 1 if method == "infer" else _batch(args)
                        out = await self._openpi(loop, method, rid, args)
                    else:
                        req = P.decode(data)
                        rid, method = _echo_id(req.get("id")), req.get("method")
                        args = req.get("args", {})
                        batch = _batch(args)
                        out = P.reply(rid, await self._run(loop, method, args))
                except P.ProtocolError as e:
                    code, msg = e.code, str(e)
                except Exception as e:  # a model error must not take the server down
                    code, msg = "internal", f"{type(e).__name__}: {str(e)[:200]}"
                if code is not None:
                    # openpi's clients raise on a text frame only: anything that is not a named call of ours
                    out = (f"{code}: {msg}" if method in (None, "infer") else
                           O.pack({O.ID: rid, "ok": False, "error": {"code": code, "message": msg}})) if openpi \
                        else P.error(rid, code, msg)
                await connection.send(out)
                self.log_event({"event": "request", "client": name, "id": rid,
                                "method": method if method in (*AuditService.METHODS, "infer") else
                                (None if method is None else P.short(method)), "batch": batch,
                                "bytes": len(data), "ms": round(1000 * (time.perf_counter() - t0), 3),
                                "ok": code is None, "error": code, "message": msg or None})
        except websockets.ConnectionClosed:
            pass
        finally:
            self.open[name] = max(0, self.open.get(name, 1) - 1)
            self.log_event({"event": "disconnect", "client": name})

    async def _main(self, ready: threading.Event | None = None) -> None:
        from websockets.asyncio.server import serve

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with serve(self._handle, self.cfg.host, self.cfg.port, process_request=self._process_request,
                         max_size=self.cfg.max_request_bytes, max_queue=self.cfg.max_queue, compression=None,
                         ping_interval=20,
                         ping_timeout=60) as server:
            self.port = server.sockets[0].getsockname()[1]
            self.log_event({"event": "listening", "host": self.cfg.host, "port": self.port,
                            "architecture": self.service.arch})
            if ready is not None:
                ready.set()
            await self._stop.wait()

    def _listen_error(self, e: OSError) -> GuardVLAError:
        return GuardVLAError(f"cannot listen on {self.cfg.host}:{self.cfg.port}: {e.strerror or e} (another server "
                             f"there? pick another --port, or 0 for any free one)")

    def serve_forever(self) -> None:
        try:
            asyncio.run(self._main())
        except OSError as e:
            raise self._listen_error(e) from None
        finally:
            self.pool.shutdown(wait=False)

    def start(self) -> "AuditServer":
        """Serve from a background thread; returns once the port is bound (a bind error is raised here)."""
        ready, failed = threading.Event(), []

        def serve():
            try:
                asyncio.run(self._main(ready))
            except OSError as e:
                failed.append(e)
                ready.set()
        self._thread = threading.Thread(target=serve, daemon=True)
        self._thread.start()
        if not ready.wait(30):
            raise GuardVLAError("the audit server did not start within 30 s")
        if failed:
            raise self._listen_error(failed[0])
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10)
        self.pool.shutdown(wait=False)

    @property
    def url(self) -> str:
        return f"ws://{self.cfg.host}:{self.port}"


def build_server(checkpoint: str | Path, tokens: dict[str, str], cfg: ServerConfig | None = None,
                 log_event: Callable[[dict], None] | None = None) -> AuditServer:
    cfg = cfg or ServerConfig()
    return AuditServer(AuditService(LocalSuspect(from_pretrained(checkpoint)), cfg), tokens, cfg, log_event)
