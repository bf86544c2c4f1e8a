"""Schemas of the records that come from outside: each field's type, range and size, checked where it is read.

One mechanism throughout (pydantic): a record is a ``Record`` model; ``read_json`` reads a file with a size cap
and a nesting-depth cap before parsing, then validates it, and ``check`` validates an object already parsed. A
record that fails gets one line naming the file, the field and the rule, e.g.

    ownership key runs/x/key: key.json: evidence.imprint_key: a hex string of 32 to 128 digits (got 'zz')

The records (issue 54): an ownership key's key.json (its exact-test section), checksums.json and signature.json,
the audit log's receipts, a LeRobot data set's info.json and episode metadata, and registered model names (``model_name``); further surfaces add their models here.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError

from guardvla.errors import GuardVLAError

MAX_DEPTH = 32
"""The deepest nesting of objects and arrays a record may have."""
MAX_BYTES = 16 << 20
"""The largest record file read (16 MiB)."""

Hex64 = Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")]
Hex128 = Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{128}$")]
ImprintKey = Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{32,128}$")]
Text = Annotated[str, StringConstraints(max_length=4096)]


class Record(BaseModel):
    """Base of every external record: strict types (no "1" for 1), unknown fields kept."""

    model_config = ConfigDict(strict=True, extra="allow", frozen=True)


class EvidenceSection(Record):
    """key.json's ``evidence``: what the exact test reads (guard/evidence.evidence_spec)."""

    method: Literal["keyed-subspace"]
    secret: Annotated[str, StringConstraints(min_length=1, max_length=256)]
    imprint_key: ImprintKey
    seed: Annotated[int, Field(ge=0, lt=2**63)]
    hidden: Annotated[int, Field(ge=1, le=65536)]
    dim: Annotated[int, Field(ge=2, le=1 << 20)]
    alpha: Annotated[float, Field(gt=0, le=0.05)]
    frames: Annotated[int, Field(ge=1, le=100_000)]
    view_index: Annotated[list[Annotated[int, Field(ge=0, le=16)]], Field(min_length=1, max_length=16)]
    carrier: Annotated[str, StringConstraints(min_length=1, max_length=64)]
    carrier_config: dict[str, Any]
    reference: dict[str, Any] | None = None
    vision: Annotated[str, StringConstraints(max_length=64)] = ""
    align: bool = True


class Checksums(Record):
    """checksums.json: sha256 of each file of the key."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True, populate_by_name=True)
    key_json: Hex64 = Field(alias="key.json")
    projector: Hex64 = Field(alias="trigger_projector.safetensors")
    head: Hex64 = Field(alias="classifier_head.safetensors")


class Signature(Record):
    """signature.json: the owner's Ed25519 signature over checksums.json."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)
    algorithm: Literal["ed25519"]
    public_key: Hex64
    signed: Literal["checksums.json"]
    signature: Hex128


class Receipt(Record):
    """A receipt of the audit log (Registry.log_audit): what a verifier keeps to check the log later."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)
    format: Literal["guardvla-audit-head/1"]
    registry_id: Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{8,64}$")]
    audit_id: Annotated[int, Field(ge=1, lt=2**63)]
    row_hash: Hex64
    public_key: Hex64
    signature: Hex128


MODEL_NAME = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}")
"""A registered model's name: lowercase letters, digits, '.', '_' and '-', starting with a letter or digit, at
most 64 characters (so never a path, an empty string or a terminal escape)."""


def model_name(name: Any) -> str:
    """``name`` when it follows MODEL_NAME; a one-line error otherwise."""
    if not isinstance(name, str) or MODEL_NAME.fullmatch(name) is None:
        shown = repr(name)[:40] if isinstance(name, str) else type(name).__name__
        raise GuardVLAError(f"model name {shown} is not allowed: lowercase letters, digits, '.', '_' and '-', "
                            "starting with a letter or digit, at most 64 characters")
    return name


class Feature(Record):
    """One feature of a LeRobot data set's info.json."""

    dtype: Annotated[str, StringConstraints(min_length=1, max_length=32)]
    shape: Annotated[list[Annotated[int, Field(ge=0, lt=2**31)]], Field(max_length=8)] = []


class LeRobotInfo(Record):
    """A LeRobot data set's meta/info.json (the fields import reads)."""

    codebase_version: Annotated[str, StringConstraints(pattern=r"^v\d+(\.\d+)*$")] = "v2.1"
    fps: Annotated[float, Field(gt=0, le=10_000)] = 10
    features: Annotated[dict[Annotated[str, StringConstraints(min_length=1, max_length=128)], Feature],
                        Field(min_length=1, max_length=1024)]
    video_path: Annotated[str, StringConstraints(min_length=1, max_length=512)] | None = None
    chunks_size: Annotated[int, Field(ge=1, le=10**9)] = 1000


class EpisodeMeta(Record):
    """One line of a LeRobot v2.x meta/episodes.jsonl (or a row of v3.0 meta/episodes/)."""

    episode_index: Annotated[int, Field(ge=0, lt=2**63)]
    length: Annotated[int, Field(ge=0, lt=2**40)]


R = TypeVar("R", bound=Record)


def depth(obj: Any, limit: int = MAX_DEPTH) -> int:
    """The nesting depth of a parsed JSON value, counted without recursion; stops past ``limit``."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, (dict, list)):
            deepest = max(deepest, d)
            if deepest > limit:
                return deepest
            stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return deepest


def _brief(e: ValidationError) -> str:
    err = e.errors(include_url=False)[0]
    where = ".".join(str(p) for p in err["loc"]) or "(the record)"
    got = err.get("input")
    shown = repr(got) if not isinstance(got, (dict, list)) else type(got).__name__
    more = f" (and {e.error_count() - 1} more)" if e.error_count() > 1 else ""
    return f"{where}: {err['msg'].lower()} (got {shown[:40]}){more}"


def check(model: type[R], obj: Any, where: str) -> R:
    """``obj`` validated as ``model``; a one-line GuardVLAError naming ``where``, the field and the rule."""
    if depth(obj) > MAX_DEPTH:
        raise GuardVLAError(f"{where}: nested deeper than {MAX_DEPTH} levels")
    try:
        return model.model_validate(obj)
    except ValidationError as e:
        raise GuardVLAError(f"{where}: {_brief(e)}") from None


def load_json(path: Path, where: str) -> Any:
    """A JSON file parsed, refused on one line when missing, larger than MAX_BYTES, not UTF-8 JSON, or nested
    deeper than MAX_DEPTH (checked on the text before parsing: no RecursionError)."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise GuardVLAError(f"{where} cannot be read ({type(e).__name__})") from None
    if size > MAX_BYTES:
        raise GuardVLAError(f"{where} is {size} bytes, more than {MAX_BYTES}")
    raw = path.read_bytes()
    if _text_depth(raw) > MAX_DEPTH:
        raise GuardVLAError(f"{where}: nested deeper than {MAX_DEPTH} levels")
    try:
        return json.loads(raw.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise GuardVLAError(f"{where} is not valid JSON ({' '.join(str(e).split())[:80]})") from None


def _text_depth(raw: bytes) -> int:
    """The bracket depth of JSON text, outside strings (an upper bound of the parsed depth)."""
    deepest = d = 0
    in_str = esc = False
    for c in raw:
        if in_str:
            if esc:
                esc = False
            elif c == 0x5C:  # backslash
                esc = True
            elif c == 0x22:
                in_str = False
        elif c == 0x22:
            in_str = True
        elif c in (0x5B, 0x7B):
            d += 1
            deepest = max(deepest, d)
        elif c in (0x5D, 0x7D):
            d -= 1
    return deepest


def read_json(path: Path, model: type[R], where: str) -> R:
    """A record file read (load_json) and validated (check)."""
    return check(model, load_json(path, where), where)


__all__ = ["Checksums", "EpisodeMeta", "EvidenceSection", "Feature", "LeRobotInfo", "MAX_BYTES", "MAX_DEPTH", "MODEL_NAME", "Receipt", "Record", "Signature",
           "check", "depth", "load_json", "model_name", "read_json"]
