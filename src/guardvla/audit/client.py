"""The verifier's side of the audit connection: a blocking client and the :class:`RemoteSuspect` built on it."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

from guardvla.audit import protocol as P
from guardvla.audit.suspect import Suspect
from guardvla.config import GuardVLAError
from guardvla.models import LLMOutput

TOKEN_ENV = "GUARDVLA_AUDIT_TOKEN"


class RemoteError(GuardVLAError):
    """The server answered a request with an error reply."""

    def __init__(self, code: str, message: str):
        super().__init__(f"audit server: {code}: {message}")
        self.code = code


def resolve_token(token: str | None) -> str:
    token = token or os.environ.get(TOKEN_ENV)
    if not token:
        raise GuardVLAError(f"no audit token: pass --token-file or set {TOKEN_ENV}")
    return token


class AuditClient:
    """One websocket connection; ``call(method, **args)`` returns the result map or raises RemoteError."""

    def __init__(self, url: str, token: str, timeout: float = 300.0, max_size: int = 256 * 2**20):
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        if not url.startswith(("ws://", "wss://")):
            raise GuardVLAError(f"audit server URL must start with ws:// or wss:// (got {url!r})")
        self.url, self.timeout, self._id = url, timeout, 0
        try:
            self._cm = connect(url, additional_headers={"Authorization": f"Bearer {token}"}, max_size=max_size,
                               compression=None, proxy=None, open_timeout=30, ping_timeout=60)
            self.ws = self._cm.__enter__()
        except InvalidStatus as e:
            raise GuardVLAError(f"audit server {url} refused the connection: HTTP {e.response.status_code} "
                                f"{e.response.body.decode(errors='replace').strip()}") from None
        except OSError as e:
            raise GuardVLAError(f"cannot reach the audit server at {url}: {e}") from None

    def send_raw(self, data: bytes) -> dict[str, Any]:
        """Send one frame and return the decoded reply map (tests use it for malformed requests)."""
        self.ws.send(data)
        return P.decode(self.ws.recv(timeout=self.timeout))

    def call(self, method: str, **args: Any) -> dict[str, Any]:
        self._id += 1
        rep = self.send_raw(P.request(self._id, method, **args))
        if not rep.get("ok"):
            err = rep.get("error") or {}
            raise RemoteError(str(err.get("code")), str(err.get("message")))
        if rep.get("id") != self._id:
            raise GuardVLAError(f"audit server replied to request {rep.get('id')} instead of {self._id}")
        return rep["result"]

    def close(self) -> None:
        self._cm.__exit__(None, None, None)

    def __enter__(self) -> "AuditClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemoteSuspect(Suspect):
    """A suspect behind an audit server; batches over the server's ``max_batch`` or request size are split."""

    def __init__(self, url: str, token: str | None = None, client: AuditClient | None = None):
        self.url = url
        self.client = client or AuditClient(url, resolve_token(token))
        self.meta = self.client.call("info")
        if self.meta.get("protocol") != P.VERSION:
            raise GuardVLAError(f"audit server speaks protocol {self.meta.get('protocol')}, this client {P.VERSION}")
        self.max_batch = int(self.meta["max_batch"])
        self.max_bytes = int(self.meta["max_request_bytes"])

    def architecture(self) -> dict[str, Any]:
        return dict(self.meta["architecture"])

    def reads_views(self) -> int | None:
        v = self.meta.get("reads_views")  # servers from before it was served do not say
        if v is None:
            return None
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise GuardVLAError(f"audit server info: reads_views must be a positive integer, got {v!r}")
        return v

    def _split(self, method: str, n: int, args_of) -> list[dict[str, Any]]:
        """One call per part, each within the server's batch and request-size limits."""
        one = len(P.request(0, method, **args_of(slice(0, 1))))
        step = max(1, min(self.max_batch, int(0.9 * self.max_bytes) // max(one, 1)))
        return [self.client.call(method, **args_of(slice(s, s + step))) for s in range(0, n, step)]

    def act(self, images: np.ndarray, proprio: np.ndarray, instructions: list[str]) -> np.ndarray:
        parts = self._split("act", len(images), lambda sl: dict(
            images=np.ascontiguousarray(images[sl], np.uint8), proprio=np.asarray(proprio[sl], np.float32),
            instructions=list(instructions[sl])))
        return np.concatenate([p["actions"] for p in parts])

    def vision(self, images: np.ndarray) -> torch.Tensor:
        parts = self._split("vision", len(images), lambda sl: dict(images=np.ascontiguousarray(images[sl], np.uint8)))
        return torch.from_numpy(np.concatenate([p["features"] for p in parts]))

    def llm(self, visual_tokens: torch.Tensor, proprio: np.ndarray, instructions: list[str]) -> LLMOutput:
        v = visual_tokens.detach().cpu().float().numpy()
        parts = self._split("llm", len(v), lambda sl: dict(
            visual_tokens=v[sl], proprio=np.asarray(proprio[sl], np.float32), instructions=list(instructions[sl])))
        segments = {k: slice(a, b) for k, (a, b) in parts[0]["segments"].items()}
        return LLMOutput((torch.from_numpy(np.concatenate([p["last_hidden"] for p in parts])),), segments,
                         torch.from_numpy(np.concatenate([p["attention_mask"] for p in parts])))

    def act_tokens(self, visual_tokens: torch.Tensor, proprio: np.ndarray, instructions: list[str]) -> np.ndarray:
        v = visual_tokens.detach().cpu().float().numpy()
        parts = self._split("act_tokens", len(v), lambda sl: dict(
            visual_tokens=v[sl], proprio=np.asarray(proprio[sl], np.float32), instructions=list(instructions[sl])))
        return np.concatenate([p["actions"] for p in parts])

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> "RemoteSuspect":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
