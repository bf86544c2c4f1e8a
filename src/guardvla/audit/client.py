"""The verifier's side of the audit connection: a blocking client and the :class:`RemoteSuspect` built on it."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

from guardvla import constants as K
from guardvla.audit import openpi as O
from guardvla.audit import protocol as P
from guardvla.audit.suspect import Suspect
from guardvla.config import GuardVLAError
from guardvla.models import LLMOutput

TOKEN_ENV = "GUARDVLA_AUDIT_TOKEN"


class RemoteError(GuardVLAError):
    """The server answered a request with an error reply."""

    def __init__(self, code: str, message: str):
        super().__init__(f"audit server: {code[:40]}: {message[:300]}")
        self.code, self.message = code, message

    def __reduce__(self):  # crosses process boundaries (rollout workers) with its two arguments
        return RemoteError, (self.code, self.message)


def bad_reply(url: str, what: str) -> GuardVLAError:
    return GuardVLAError(f"audit server {url} sent a bad reply: {what[:300]}")


def resolve_token(token: str | None) -> str:
    token = token or os.environ.get(TOKEN_ENV)
    if not token:
        raise GuardVLAError(f"no audit token: pass --token-file or set {TOKEN_ENV}")
    return token


METADATA_TIMEOUT_S = 30.0
"""How long an openpi-framed connection waits for the server's metadata (a server of ours sends none)."""


class Framing:
    """How a server frames its messages: ours (audit/protocol.py). A subclass for each other wire format."""

    auth = "Bearer"
    speaks_first = False
    """Whether the server sends a frame (its metadata) before the first request."""

    def decode(self, raw: bytes | str, finite: bool) -> dict[str, Any]:
        return P.decode(raw, finite=finite)

    def request(self, rid: int, method: str, args: dict[str, Any]) -> bytes:
        return P.request(rid, method, **args)

    def reply(self, rep: dict[str, Any]) -> dict[str, Any]:
        """A decoded reply with its request id under ``id``."""
        return rep

    def offers(self, metadata: dict[str, Any] | None, method: str) -> bool:
        return True


class OpenpiFraming(Framing):
    """openpi's framing (audit/openpi.py): its metadata on connect, errors as text frames, the module calls
    listed in the metadata."""

    auth = "Api-Key"
    speaks_first = True

    def decode(self, raw: bytes | str, finite: bool) -> dict[str, Any]:
        if isinstance(raw, str):  # openpi's servers report an error as a text frame
            raise RemoteError("server_error", raw)
        return O.unpack(raw, finite=finite)

    def request(self, rid: int, method: str, args: dict[str, Any]) -> bytes:
        return O.pack({O.METHOD: method, O.ID: rid, **args})

    def reply(self, rep: dict[str, Any]) -> dict[str, Any]:
        return {**rep, "id": rep.get(O.ID)}

    def offers(self, metadata: dict[str, Any] | None, method: str) -> bool:
        return method in (metadata or {}).get(O.METHODS_FIELD, [])


class AuditClient:
    """One websocket connection; ``call(method, **args)`` returns the result map or raises RemoteError."""

    def __init__(self, url: str, token: str, timeout: float = 300.0, max_size: int = 256 * 2**20):
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        self.openpi = url.startswith(O.SCHEME)
        self.framing = OpenpiFraming() if self.openpi else Framing()
        wire = url[len(O.SCHEME):] if self.openpi else url
        if not wire.startswith(("ws://", "wss://")):
            raise GuardVLAError(f"audit server URL must start with ws://, wss:// or {O.SCHEME}ws:// (got {url!r})")
        self.url, self.timeout, self._id = url, timeout, 0
        self.metadata: dict[str, Any] | None = None
        auth = f"{self.framing.auth} {token}"
        try:
            self._cm = connect(wire, additional_headers={"Authorization": auth}, max_size=max_size,
                               compression=None, proxy=None, open_timeout=30, ping_timeout=60)
            self.ws = self._cm.__enter__()
        except InvalidStatus as e:
            raise GuardVLAError(f"audit server {url} refused the connection: HTTP {e.response.status_code} "
                                f"{e.response.body.decode(errors='replace').strip()}") from None
        except OSError as e:
            raise GuardVLAError(f"cannot reach the audit server at {url}: {e}") from None
        if self.framing.speaks_first:  # its metadata
            timeout, self.timeout = self.timeout, min(self.timeout, METADATA_TIMEOUT_S)
            try:
                self.metadata = self._decode(self._recv())
            except GuardVLAError:
                self.close()
                raise
            finally:
                self.timeout = timeout

    def _decode(self, raw: bytes | str, finite: bool = True) -> dict[str, Any]:
        try:
            return self.framing.decode(raw, finite)
        except P.ProtocolError as e:
            raise bad_reply(self.url, str(e)) from None

    def _recv(self, data: bytes | None = None) -> bytes | str:
        from websockets.exceptions import ConnectionClosed

        try:
            if data is not None:
                self.ws.send(data)
            return self.ws.recv(timeout=self.timeout)
        except TimeoutError:
            raise GuardVLAError(f"audit server {self.url} sent no reply within {self.timeout:g} s") from None
        except ConnectionClosed as e:
            why = f"code {e.rcvd.code} {e.rcvd.reason[:80]}".strip() if e.rcvd else "no close frame"
            raise GuardVLAError(f"audit server {self.url} closed the connection ({why})") from None
        except OSError as e:
            raise GuardVLAError(f"audit server {self.url}: connection lost ({type(e).__name__})") from None

    def send_raw(self, data: bytes, finite: bool = True) -> dict[str, Any]:
        """Send one frame and return the decoded reply map (tests use it for malformed requests); every way the
        server can fail (closing, going silent, sending garbage) is a one-line GuardVLAError. ``finite=False``
        lets non-finite floats through (actions: the rollout counts such a trial as a failure)."""
        return self._decode(self._recv(data), finite)

    def offers(self, method: str) -> bool:
        """Whether the server answers ``method`` (an openpi server says so in its metadata; ours answer all)."""
        return self.framing.offers(self.metadata, method)

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """openpi's one call: an observation in, its reply map (``actions``) out."""
        return self.send_raw(O.pack(obs), finite=False)

    def request_bytes(self, method: str, **args: Any) -> int:
        """The size of a call's frame (batches are split to fit the server's request limit)."""
        return len(self.framing.request(0, method, args))

    def call(self, method: str, finite: bool = True, **args: Any) -> dict[str, Any]:
        self._id += 1
        if not self.offers(method):
            offered = (self.metadata or {}).get(O.METHODS_FIELD) or ["infer"]
            raise GuardVLAError(f"the openpi server at {self.url} does not offer the call {method!r} (it offers "
                                f"{', '.join(map(str, offered))[:200]})")
        rep = self.framing.reply(self.send_raw(self.framing.request(self._id, method, args), finite=finite))
        if not isinstance(rep.get("ok"), bool):
            raise bad_reply(self.url, "no boolean 'ok' field")
        if not rep["ok"]:
            err = rep.get("error") if isinstance(rep.get("error"), dict) else {}
            raise RemoteError(str(err.get("code")), str(err.get("message")))
        if rep.get("id") != self._id:
            raise bad_reply(self.url, f"the reply is to request {P.short(rep.get('id'))}, not {self._id}")
        if not isinstance(rep.get("result"), dict):
            raise bad_reply(self.url, f"the result of {method} is not a map")
        return rep["result"]

    def close(self) -> None:
        self._cm.__exit__(None, None, None)

    def __enter__(self) -> "AuditClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemoteSuspect(Suspect):
    """A suspect behind an audit server; batches over the server's ``max_batch`` or request size are split."""

    def __init__(self, url: str, token: str | None = None, client: AuditClient | None = None,
                 timeout: float = 300.0):
        self.url = url
        self.client = client or AuditClient(url, resolve_token(token), timeout=timeout)
        self.meta = self.client.call("info")
        if self.meta.get("protocol") != P.VERSION:
            raise GuardVLAError(f"audit server speaks protocol {P.short(self.meta.get('protocol'))}, this client "
                                f"{P.VERSION}")
        if not isinstance(self.meta.get("architecture"), dict):
            raise bad_reply(url, "info: architecture is not a map")
        self.max_batch = self._positive("max_batch")
        self.max_bytes = self._positive("max_request_bytes")
        self.chunk = self._positive("chunk_size")

    def _positive(self, field: str) -> int:
        v = self.meta.get(field)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise bad_reply(self.url, f"info: {field} must be a positive integer, got {P.short(v)}")
        return v

    def _array(self, part: dict[str, Any], name: str, shape: tuple) -> np.ndarray:
        """A reply's array, checked: present, numeric, of ``shape`` (None: any size there)."""
        a = part.get(name)
        if not isinstance(a, np.ndarray) or a.dtype.kind not in "fiu":
            raise bad_reply(self.url, f"{name} is missing or not a numeric array")
        if a.ndim != len(shape) or any(w is not None and w != g for w, g in zip(shape, a.shape)):
            raise bad_reply(self.url, f"{name} has shape {list(a.shape)}, expected "
                                      f"{['*' if w is None else w for w in shape]}")
        return a

    def architecture(self) -> dict[str, Any]:
        return dict(self.meta["architecture"])

    def reads_views(self) -> int | None:
        v = self.meta.get("reads_views")  # servers from before it was served do not say
        if v is None:
            return None
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise GuardVLAError(f"audit server info: reads_views must be a positive integer, got {v!r}")
        return v

    def _split(self, method: str, n: int, args_of, finite: bool = True) -> list[tuple[int, dict[str, Any]]]:
        """One call per part, each within the server's batch and request-size limits: (part size, result)."""
        one = self.client.request_bytes(method, **args_of(slice(0, 1)))
        step = max(1, min(self.max_batch, int(0.9 * self.max_bytes) // max(one, 1)))
        return [(min(step, n - s), self.client.call(method, finite=finite, **args_of(slice(s, s + step))))
                for s in range(0, n, step)]

    def _actions(self, parts) -> np.ndarray:
        """Action chunks (b, chunk, ACTION_DIM) as float32; non-finite values pass (a failed trial, not an error)."""
        out = [self._array(p, "actions", (b, self.chunk, K.ACTION_DIM)) for b, p in parts]
        with np.errstate(over="ignore", invalid="ignore"):
            return np.concatenate(out).astype(np.float32)

    def act(self, images: np.ndarray, proprio: np.ndarray, instructions: list[str]) -> np.ndarray:
        return self._actions(self._split("act", len(images), lambda sl: dict(
            images=np.ascontiguousarray(images[sl], np.uint8), proprio=np.asarray(proprio[sl], np.float32),
            instructions=list(instructions[sl])), finite=False))

    def vision(self, images: np.ndarray) -> torch.Tensor:
        parts = self._split("vision", len(images), lambda sl: dict(images=np.ascontiguousarray(images[sl], np.uint8)))
        return torch.from_numpy(np.concatenate([self._array(p, "features", (b, None, None)) for b, p in parts])
                                .astype(np.float32))

    def llm(self, visual_tokens: torch.Tensor, proprio: np.ndarray, instructions: list[str]) -> LLMOutput:
        v = visual_tokens.detach().cpu().float().numpy()
        parts = self._split("llm", len(v), lambda sl: dict(
            visual_tokens=v[sl], proprio=np.asarray(proprio[sl], np.float32), instructions=list(instructions[sl])))
        seg = parts[0][1].get("segments")
        try:
            segments = {str(k): slice(int(a), int(b)) for k, (a, b) in seg.items()}
        except (AttributeError, TypeError, ValueError):
            raise bad_reply(self.url, "llm: segments is not a map of [start, stop] pairs") from None
        hidden = [self._array(p, "last_hidden", (b, None, None)) for b, p in parts]
        mask = [self._array(p, "attention_mask", (b, None)) for b, p in parts]
        return LLMOutput((torch.from_numpy(np.concatenate(hidden).astype(np.float32)),), segments,
                         torch.from_numpy(np.concatenate(mask)))

    def act_tokens(self, visual_tokens: torch.Tensor, proprio: np.ndarray, instructions: list[str]) -> np.ndarray:
        v = visual_tokens.detach().cpu().float().numpy()
        return self._actions(self._split("act_tokens", len(v), lambda sl: dict(
            visual_tokens=v[sl], proprio=np.asarray(proprio[sl], np.float32), instructions=list(instructions[sl])),
            finite=False))

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> "RemoteSuspect":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class InferSuspect(RemoteSuspect):
    """A suspect behind a server that offers openpi's ``infer`` alone (actions for observations, no module
    calls): benign-mode rollouts go through it, one observation per call; trigger mode cannot (its connection
    and closing are RemoteSuspect's; nothing else is)."""

    def __init__(self, url: str, token: str | None = None, client: AuditClient | None = None,
                 timeout: float = 300.0):
        self.url = url
        self.client = client or AuditClient(url, resolve_token(token), timeout=timeout)
        self.meta = dict(self.client.metadata or {})

    def _no(self, what: str):
        return GuardVLAError(f"the server at {self.url} offers only infer: {what} needs the module calls "
                             f"vision and llm, which it does not expose")

    def architecture(self) -> dict[str, Any]:
        raise self._no("the key's interface check")

    def act(self, images: np.ndarray, proprio: np.ndarray, instructions: list[str]) -> np.ndarray:
        out = []
        for i in range(len(images)):
            rep = self.client.infer({O.IMAGE: np.ascontiguousarray(images[i, 0], np.uint8),
                                     O.WRIST: np.ascontiguousarray(images[i, min(1, images.shape[1] - 1)], np.uint8),
                                     O.STATE: np.asarray(proprio[i], np.float32), O.PROMPT: str(instructions[i])})
            a = rep.get("actions")
            if not isinstance(a, np.ndarray) or a.dtype.kind not in "fiu" or a.ndim != 2 or a.shape[1] != K.ACTION_DIM:
                raise bad_reply(self.url, f"infer: actions must be a (chunk, {K.ACTION_DIM}) numeric array")
            out.append(a)
        if len({a.shape for a in out}) > 1:
            raise bad_reply(self.url, "infer: the action chunks differ in length between observations")
        with np.errstate(over="ignore", invalid="ignore"):
            return np.stack(out).astype(np.float32)

    def vision(self, images: np.ndarray) -> torch.Tensor:
        raise self._no("trigger mode")

    def llm(self, visual_tokens: torch.Tensor, proprio: np.ndarray, instructions: list[str]) -> LLMOutput:
        raise self._no("trigger mode")

    def act_tokens(self, visual_tokens: torch.Tensor, proprio: np.ndarray, instructions: list[str]) -> np.ndarray:
        raise self._no("the behaviour-level trigger mode")



def connect(url: str, token: str | None = None, timeout: float = 300.0) -> RemoteSuspect | InferSuspect:
    """The suspect at ``url``: every module call (ours, or an openpi-framed server that lists them), or infer
    alone (an openpi server of its own)."""
    client = AuditClient(url, resolve_token(token), timeout=timeout)
    if client.offers("vision"):
        return RemoteSuspect(url, client=client)
    return InferSuspect(url, client=client)
