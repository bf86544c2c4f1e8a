"""The audit wire format: msgpack messages over websockets, numpy arrays as typed byte blocks.

Request:  {"id": int, "method": str, "args": {...}}
Reply:    {"id": int, "ok": true, "result": {...}}   or   {"id": int, "ok": false, "error": {"code", "message"}}

An array travels as ``{"__ndarray__": bytes, "dtype": str, "shape": [int, ...]}`` (C order, little endian).
``decode`` trusts nothing: the message must be a map, arrays must have an allowed dtype, a sane rank and exactly the
bytes their shape needs, and float arrays must be finite. Every violation is a :class:`ProtocolError` whose message
names the field, and the server sends it back as an error reply.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

VERSION = 1
ALLOWED_DTYPES = ("uint8", "int32", "int64", "float16", "float32", "float64", "bool")
MAX_NDIM = 6
MAX_DEPTH = 8
MAX_DIM = 2**31
"""The largest length of one array axis (numpy's own limit on a shape is lower than msgpack's integers)."""


class ProtocolError(ValueError):
    """A message that cannot be accepted; ``code`` is the error code the reply carries."""

    def __init__(self, message: str, code: str = "bad_request"):
        super().__init__(message)
        self.code = code


def short(v: Any, n: int = 40) -> str:
    """A peer's value as at most ``n`` characters of its repr (never echoed or logged whole)."""
    r = repr(v)
    return r if len(r) <= n else r[: n - 3] + "..."


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in ALLOWED_DTYPES:
            raise TypeError(f"cannot send an array of dtype {obj.dtype.name}")
        a = np.asarray(obj, dtype=obj.dtype.newbyteorder("<"), order="C")  # (ascontiguousarray makes 0-d 1-d)
        return {"__ndarray__": a.tobytes(), "dtype": a.dtype.name, "shape": list(a.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send an object of type {type(obj).__name__}")


def encode(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def _array(d: dict, where: str, finite: bool = True) -> np.ndarray:
    data, dtype, shape = d.get("__ndarray__"), d.get("dtype"), d.get("shape")
    if not isinstance(data, bytes):
        raise ProtocolError(f"{where}: array data must be bytes")
    if dtype not in ALLOWED_DTYPES:
        raise ProtocolError(f"{where}: dtype {dtype!r} is not one of {', '.join(ALLOWED_DTYPES)}")
    if not isinstance(shape, list) or len(shape) > MAX_NDIM or not all(
            isinstance(s, int) and not isinstance(s, bool) and 0 <= s < MAX_DIM for s in shape):
        raise ProtocolError(f"{where}: shape must be a list of at most {MAX_NDIM} integers in [0, {MAX_DIM})")
    dt = np.dtype(dtype).newbyteorder("<")
    want = math.prod(shape) * dt.itemsize
    if len(data) != want:
        raise ProtocolError(f"{where}: {len(data)} bytes for shape {shape} of {dtype} (needs {want})")
    if math.prod(max(s, 1) for s in shape) * dt.itemsize >= 2**62:  # numpy's limit, zero-length axes or not
        raise ProtocolError(f"{where}: shape {shape} is larger than any array can be")
    a = np.frombuffer(data, dtype=dt).reshape(tuple(shape)).astype(dt.newbyteorder("="), copy=True)
    if finite and a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ProtocolError(f"{where}: contains NaN or infinite values", code="non_finite")
    return a


def _walk(obj: Any, where: str, depth: int, finite: bool = True) -> Any:
    if depth > MAX_DEPTH:
        raise ProtocolError(f"{where}: nested deeper than {MAX_DEPTH}")
    if isinstance(obj, dict):
        if "__ndarray__" in obj:
            return _array(obj, where, finite)
        if not all(isinstance(k, str) for k in obj):
            raise ProtocolError(f"{where}: map keys must be strings")
        return {k: _walk(v, f"{where}.{k[:40]}", depth + 1, finite) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_walk(v, f"{where}[{i}]", depth + 1, finite) for i, v in enumerate(obj)]
    if finite and isinstance(obj, float) and not math.isfinite(obj):
        raise ProtocolError(f"{where}: NaN or infinite number", code="non_finite")
    return obj


def decode(data: bytes | str, finite: bool = True) -> dict[str, Any]:
    """Bytes -> a message map with arrays restored; a :class:`ProtocolError` for anything malformed
    (``finite=False``: NaN and infinities are let through, for the caller to judge)."""
    if isinstance(data, str):
        raise ProtocolError("messages must be binary msgpack frames, not text")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:  # msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        raise ProtocolError(f"not a msgpack message: {type(e).__name__}: {str(e)[:80]}") from None
    if not isinstance(obj, dict):
        raise ProtocolError(f"a message must be a map, got {type(obj).__name__}")
    if "__ndarray__" in obj:
        raise ProtocolError("a message must be a map of fields, not an array")
    return _walk(obj, "message", 0, finite)


def request(rid: int, method: str, **args: Any) -> bytes:
    return encode({"id": rid, "method": method, "args": args})


def reply(rid: Any, result: dict[str, Any]) -> bytes:
    return encode({"id": rid, "ok": True, "result": result})


def error(rid: Any, code: str, message: str) -> bytes:
    return encode({"id": rid, "ok": False, "error": {"code": code, "message": message}})
