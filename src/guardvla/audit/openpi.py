"""openpi's policy-server wire format, spoken beside ours (``guardvla serve --protocol openpi``).

openpi (and LeRobot's remote policies, which follow it) serve a policy over a websocket: on connect the server
sends its metadata, then each binary frame from the client is one observation and each reply its action chunk.
Messages are msgpack, an array travels as ``{b"__ndarray__": True, b"data": bytes, b"dtype": "<f4", b"shape":
[...]}`` and a numpy scalar as ``{b"__npgeneric__": True, b"data": value, b"dtype": ...}``; a server error is a
text frame; the client authenticates with ``Authorization: Api-Key <key>`` (openpi-client's ``api_key``).

An unmodified ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` gets actions from our server:

    observation  {"observation/image": uint8 (H, W, 3), "observation/wrist_image": uint8 (H, W, 3),
                  "observation/state": float (4,) proprio (x, y, z, gripper opening) or LIBERO's 8-D state,
                  "prompt": str}
    reply        {"actions": float32 (chunk, 7), "server_timing": {"infer_ms": float}}

The calls verification needs (``vision``, ``llm``, ``act_tokens``, ``info``) travel in the same framing as an
observation map that names them: ``{"guardvla/method": name, "guardvla/id": int, **args}`` -> ``{"guardvla/id",
"ok", "result" | "error"}``; the metadata lists them under ``guardvla_methods``. A server without them (openpi's
own) offers ``infer`` alone: verification through it can run the success-rate gate and nothing that needs the
trigger modules (guard/verify.py says so in its record). Decoding trusts nothing: the same checks as
audit/protocol.py (dtypes, ranks, sizes, finite floats) apply to both framings.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from guardvla import constants as K
from guardvla.audit import protocol as P

SCHEME = "openpi+"
"""A URL ``openpi+ws://HOST:PORT`` names a server that speaks openpi's framing (``verify --protocol openpi``)."""
METHOD, ID = "guardvla/method", "guardvla/id"
IMAGE, WRIST, STATE, PROMPT = "observation/image", "observation/wrist_image", "observation/state", "prompt"
METHODS_FIELD = "guardvla_methods"


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in P.ALLOWED_DTYPES:
            raise TypeError(f"cannot send an array of dtype {obj.dtype.name}")
        a = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send an object of type {type(obj).__name__}")


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def _ours(obj: Any, where: str, depth: int) -> Any:
    """openpi's array and scalar maps -> audit/protocol.py's array form (checked there); other maps keep str keys."""
    if depth > P.MAX_DEPTH:
        raise P.ProtocolError(f"{where}: nested deeper than {P.MAX_DEPTH}")
    if isinstance(obj, dict):
        if b"__ndarray__" in obj or b"__npgeneric__" in obj:
            dtype = obj.get(b"dtype")
            try:
                name = np.dtype(dtype.decode() if isinstance(dtype, bytes) else dtype).name
            except (TypeError, ValueError, AttributeError):
                raise P.ProtocolError(f"{where}: dtype {P.short(dtype)} is not a numpy dtype") from None
            if isinstance(dtype, (str, bytes)) and (dtype.decode() if isinstance(dtype, bytes) else dtype)[:1] == ">":
                raise P.ProtocolError(f"{where}: big-endian arrays are not accepted")
            if b"__npgeneric__" in obj:
                v = obj.get(b"data")
                if isinstance(v, (bytes, dict, list)):
                    raise P.ProtocolError(f"{where}: a scalar's data must be a number")
                return v
            shape = obj.get(b"shape")
            return {"__ndarray__": obj.get(b"data"), "dtype": name,
                    "shape": list(shape) if isinstance(shape, (list, tuple)) else shape}
        if not all(isinstance(k, str) for k in obj):
            raise P.ProtocolError(f"{where}: map keys must be strings")
        return {k: _ours(v, f"{where}.{k[:40]}", depth + 1) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_ours(v, f"{where}[{i}]", depth + 1) for i, v in enumerate(obj)]
    return obj


def unpack(data: bytes | str, finite: bool = True) -> dict[str, Any]:
    """An openpi frame -> a message map with arrays restored; a ProtocolError naming the field otherwise."""
    if isinstance(data, str):
        raise P.ProtocolError("messages must be binary msgpack frames, not text")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False, use_list=True)
    except Exception as e:  # msgpack raises several types
        raise P.ProtocolError(f"not a msgpack message: {type(e).__name__}: {str(e)[:80]}") from None
    if not isinstance(obj, dict):
        raise P.ProtocolError(f"a message must be a map, got {type(obj).__name__}")
    ours = _ours(obj, "message", 0)
    if not isinstance(ours, dict) or "__ndarray__" in ours:
        raise P.ProtocolError("a message must be a map of fields, not an array or a scalar")
    return P._walk(ours, "message", 0, finite)


def observation_args(obs: dict[str, Any]) -> dict[str, Any]:
    """An openpi observation -> the ``act`` call's arguments for a batch of one (the server checks them further)."""
    missing = [k for k in (IMAGE, WRIST, STATE, PROMPT) if k not in obs]
    if missing:
        raise P.ProtocolError(f"observation lacks {', '.join(missing)} (keys: {IMAGE}, {WRIST}, {STATE}, {PROMPT})")
    views = []
    for k in (IMAGE, WRIST):
        a = obs[k]
        if not isinstance(a, np.ndarray) or a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3:
            raise P.ProtocolError(f"{k} must be a uint8 image (H, W, 3)")
        views.append(a)
    if views[0].shape != views[1].shape:
        raise P.ProtocolError(f"{IMAGE} and {WRIST} differ in size ({views[0].shape} and {views[1].shape})")
    state = obs[STATE]
    if not isinstance(state, np.ndarray) or state.ndim != 1 or state.dtype.kind not in "fiu":
        raise P.ProtocolError(f"{STATE} must be a numeric vector")
    if state.shape[0] == 8:  # LIBERO's state: eef position, axis-angle, two gripper joints
        state = np.concatenate([state[:3], state[6:7] - state[7:8]])
    if state.shape[0] != K.PROPRIO_DIM:
        raise P.ProtocolError(f"{STATE} must be the {K.PROPRIO_DIM}-D proprio or LIBERO's 8-D state, got "
                              f"{state.shape[0]}-D")
    if not isinstance(obs[PROMPT], str):
        raise P.ProtocolError(f"{PROMPT} must be a string")
    return {"images": np.stack(views)[None], "proprio": state.astype(np.float32)[None],
            "instructions": [obs[PROMPT]]}
