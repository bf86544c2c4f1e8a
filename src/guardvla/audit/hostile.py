"""A misbehaving audit server, to check that a verifier holds against a suspect's provider who cheats or breaks.

``HostileServer(service, mode)`` answers like the real server (``service``: an AuditService on a real model) and
then spoils the reply the way ``mode`` says: garbage bytes, a text frame, a list, no ``ok``, another id, a reply
to the wrong request, an error reply of a megabyte, NaN or huge actions, actions or features of the wrong shape,
non-finite features, an ``info`` that lies about its limits or its protocol, a closed connection, silence, a reply
over the client's frame limit, an HTTP 500 at the handshake. ``benchmarks/fuzz.py`` runs ``guardvla verify
--remote`` against every mode: each must end in a one-line error, or (NaN actions) in trials counted as failures.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from guardvla.audit import protocol as P

MODES: dict[str, str] = {
    "honest": "answers every call as the real server does",
    "garbage": "replies with bytes that are not msgpack",
    "text": "replies with a text frame",
    "list": "replies with a msgpack list instead of a map",
    "no-ok": "replies without the 'ok' field",
    "wrong-id": "replies to another request id",
    "result-not-map": "an 'ok' reply whose result is a string",
    "huge-error": "an error reply with a 1 MB message",
    "nan-actions": "act returns NaN actions",
    "huge-actions": "act returns actions of 1e30",
    "short-actions": "act returns fewer action chunks than asked",
    "actions-3d-wrong": "act returns chunks of 3-D actions",
    "actions-missing": "act's result has no 'actions'",
    "inf-features": "vision returns infinite features",
    "features-wrong-batch": "vision returns one row fewer than asked",
    "info-batch-zero": "info says max_batch 0",
    "info-batch-text": "info says max_batch 'many'",
    "info-no-architecture": "info has no architecture",
    "info-protocol": "info speaks protocol 99",
    "info-other-arch": "info claims another hidden size",
    "close-on-info": "closes the connection at the first request",
    "close-on-act": "closes the connection at the first act",
    "silent": "never replies to act",
    "oversize": "replies with a frame over the client's size limit",
    "claimed-shape": "an array whose shape claims a billion elements",
    "http-500": "fails the websocket handshake with HTTP 500",
    "spoiled": "each reply made by the ``spoil`` function given (generated replies: guardvla_fuzz.generated)",
}


class HostileServer:
    """Serve ``service`` (an AuditService) from a thread, spoiling replies per ``mode``; ``start``/``stop``."""

    def __init__(self, service, mode: str, silent_s: float = 30.0, spoil=None):
        """``spoil(method, request id, honest result) -> frame`` (bytes or str; None: close) for mode 'spoiled'."""
        if mode not in MODES:
            raise ValueError(f"unknown hostile mode {mode!r} (one of {', '.join(MODES)})")
        if (mode == "spoiled") != (spoil is not None):
            raise ValueError("mode 'spoiled' takes a spoil function, and only it does")
        self.service, self.mode, self.silent_s, self.spoil = service, mode, silent_s, spoil
        self.port: int | None = None
        self._server = None
        self._thread: threading.Thread | None = None

    # --- spoiling ---------------------------------------------------------------------------------------------
    def _reply(self, conn, req: dict[str, Any]) -> bytes | str | None:
        """The frame to send for ``req`` (None: close the connection)."""
        m, rid = self.mode, req.get("id")
        method = req.get("method")
        if m == "close-on-info" or (m == "close-on-act" and method == "act"):
            return None
        if m == "silent" and method == "act":
            time.sleep(self.silent_s)
            return None
        result = self.service.call(method, req.get("args", {}))
        if m == "spoiled":
            return self.spoil(method, rid, result)
        if method == "info":
            result = self._info(dict(result))
        elif method == "act":
            result = self._act(result)
        elif method == "vision":
            f = result["features"]
            if m == "inf-features":
                result = {"features": np.full_like(f, np.inf)}
            elif m == "features-wrong-batch":
                result = {"features": f[:-1] if len(f) > 1 else f[:0]}
        if m == "garbage":
            return b"\xc1\xc1\xc1"
        if m == "text":
            return "not a binary frame"
        if m == "list":
            return P.encode([rid, True])
        if m == "no-ok":
            return P.encode({"id": rid, "result": result})
        if m == "wrong-id":
            return P.reply((rid or 0) + 1000 if isinstance(rid, int) else 7, result)
        if m == "result-not-map":
            return P.encode({"id": rid, "ok": True, "result": "fine"})
        if m == "huge-error":
            return P.error(rid, "x" * 1000, "y" * 2**20)
        if m == "oversize":
            return P.reply(rid, {**result, "pad": b"\0" * (300 * 2**20)})
        if m == "claimed-shape" and method == "act":
            return P.encode({"id": rid, "ok": True, "result": {"actions": {"__ndarray__": b"\0" * 28,
                                                                             "dtype": "float32",
                                                                             "shape": [1000, 1000, 1000]}}})
        return P.reply(rid, result)

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        m = self.mode
        if m == "info-batch-zero":
            info["max_batch"] = 0
        elif m == "info-batch-text":
            info["max_batch"] = "many"
        elif m == "info-no-architecture":
            info.pop("architecture")
        elif m == "info-protocol":
            info["protocol"] = 99
        elif m == "info-other-arch":
            info["architecture"] = {**info["architecture"], "hidden_size": info["architecture"]["hidden_size"] + 1}
        return info

    def _act(self, result: dict[str, Any]) -> dict[str, Any]:
        a, m = result["actions"], self.mode
        if m == "nan-actions":
            return {"actions": np.full_like(a, np.nan)}
        if m == "huge-actions":
            return {"actions": np.full_like(a, 1e30)}
        if m == "short-actions":
            return {"actions": a[:-1] if len(a) > 1 else a[:0]}
        if m == "actions-3d-wrong":
            return {"actions": a[..., :3]}
        if m == "actions-missing":
            return {"moves": a}
        return result

    # --- transport ----------------------------------------------------------------------------------------------
    def _handle(self, conn) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            for data in conn:
                try:
                    req = P.decode(data, finite=False)
                except P.ProtocolError as e:
                    conn.send(P.error(None, "bad_request", str(e)))
                    continue
                out = self._reply(conn, req)
                if out is None:
                    conn.close()
                    return
                conn.send(out)
        except ConnectionClosed:
            pass

    def _process_request(self, conn, request):
        import http

        if self.mode == "http-500":
            return conn.respond(http.HTTPStatus.INTERNAL_SERVER_ERROR, "broken\n")
        return None

    def start(self) -> "HostileServer":
        from websockets.sync.server import serve

        self._server = serve(self._handle, "127.0.0.1", 0, process_request=self._process_request,
                             max_size=64 * 2**20, compression=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
        if self._thread is not None:
            self._thread.join(10)

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def __enter__(self) -> "HostileServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
