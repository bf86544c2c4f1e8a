"""Config dataclasses: validated at construction, saved with their type name, overridable from the CLI.

Every config in GuardVLA is a frozen dataclass deriving from :class:`Config`. Its ``validate`` method runs in
``__post_init__`` and raises :class:`ConfigError` with a message that names the field, the rule and the value.
``to_dict`` keeps the class name under ``"_type"`` so that ``Config.from_dict`` rebuilds the same class.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
import typing
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from guardvla.errors import ConfigError, GuardVLAError
from guardvla.io import atomic_write_text, readable


C = TypeVar("C", bound="Config")
_REGISTRY: dict[str, type["Config"]] = {}
_DEFERRED: list[bool] = []  # non-empty while apply_overrides applies several overrides (validated at the end)


@dataclasses.dataclass(frozen=True)
class Config:
    """Base of every config dataclass."""

    _type_name: ClassVar[str] = ""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        _REGISTRY[cls.__name__] = cls

    def __post_init__(self) -> None:
        if not _DEFERRED:
            self.validate()

    def validate(self) -> None:
        """Check the fields; raise ConfigError on the first broken rule."""

    # --- helpers for validate() -------------------------------------------------------------------------
    def _check(self, ok: bool, field: str, rule: str) -> None:
        if not ok:
            raise ConfigError(f"{type(self).__name__}.{field} {rule} (got {getattr(self, field)!r})")

    # --- serialisation ------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"_type": type(self).__name__}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Config):
                v = v.to_dict()
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls: type[C], d: dict[str, Any]) -> C:
        d = dict(d)
        name = d.pop("_type", cls.__name__)
        target = _REGISTRY.get(name)
        if target is None or not issubclass(target, cls):
            raise ConfigError(f"unknown config type {name!r} for {cls.__name__}")
        hints = typing.get_type_hints(target)
        known = {f.name for f in dataclasses.fields(target)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"{name}: unknown field(s) {sorted(unknown)}")
        kwargs = {}
        for k, v in d.items():
            t = hints[k]
            if isinstance(t, type) and issubclass(t, Config) and isinstance(v, dict):
                v = t.from_dict(v)
            elif _is_tuple(t) and isinstance(v, list):
                v = tuple(v)
            kwargs[k] = v
        return target(**kwargs)

    def save(self, path: str | Path) -> None:
        atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls: type[C], path: str | Path) -> C:
        p = Path(path)
        if not p.is_file():
            raise GuardVLAError(f"config file not found: {p}")
        with readable(f"config file {p}"):
            d = json.loads(p.read_text())
            if not isinstance(d, dict):
                raise GuardVLAError(f"config file {p} holds a {type(d).__name__}, not a config map")
            return cls.from_dict(d)


def _is_tuple(t: Any) -> bool:
    return typing.get_origin(t) is tuple or t is tuple


MAX_VALUE_CHARS = 4096
"""The longest ``--set`` value accepted."""


def parse_value(raw: str, t: Any, field: str) -> Any:
    """Parse one ``--set`` value (or carrier option) as the field type ``t``; ``field`` names it in errors."""
    origin = typing.get_origin(t)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(t) if a is not type(None)]
        if raw.lower() in ("none", "null"):
            return None
        t = args[0]
    if t is bool:
        if raw.lower() in ("1", "true", "yes", "on"):
            return True
        if raw.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{field} expects true/false (got {raw!r})")
    if len(raw) > MAX_VALUE_CHARS:
        raise ConfigError(f"{field}: a value of {len(raw)} characters (at most {MAX_VALUE_CHARS})")
    if t is int:
        try:
            v = int(raw)
        except ValueError:
            raise ConfigError(f"{field} expects an integer (got {raw[:40]!r})") from None
        if not -(2**63) <= v < 2**63:
            raise ConfigError(f"{field} expects an integer within 64 bits (got {raw[:40]}...)")
        return v
    if t is float:
        try:
            v = float(raw)
        except ValueError:
            raise ConfigError(f"{field} expects a number (got {raw[:40]!r})") from None
        if not math.isfinite(v):
            raise ConfigError(f"{field} expects a finite number (got {raw[:40]!r})")
        return v
    if _is_tuple(t):
        (inner, *_rest) = typing.get_args(t) or (str,)
        items = [s for s in raw.split(",") if s != ""]
        return tuple(parse_value(s, inner, field) for s in items)
    return raw


def apply_overrides(cfg: C, overrides: list[str] | tuple[str, ...]) -> C:
    """Return ``cfg`` with ``key.sub=value`` overrides applied (values parsed by the field's type).

    Tuples take comma-separated values: ``env.tasks=drawer-close,reach``.
    Every override is applied before anything is validated, so fields that must agree can change together
    (``env.backend=libero env.tasks=spatial-0``).
    """
    _DEFERRED.append(True)
    try:
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"override {item!r} must look like section.field=value")
            key, raw = item.split("=", 1)
            cfg = _override_one(cfg, key.strip().split("."), raw.strip(), key)
    finally:
        _DEFERRED.pop()
    _validate_tree(cfg)
    return cfg


def _validate_tree(cfg: Config) -> None:
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if isinstance(v, Config):
            _validate_tree(v)
    cfg.validate()


def _override_one(cfg: C, path: list[str], raw: str, full: str) -> C:
    names = {f.name for f in dataclasses.fields(cfg)}
    head = path[0]
    if head not in names:
        import difflib

        close = difflib.get_close_matches(head, sorted(names), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"unknown config key {full!r}{hint}")
    cur = getattr(cfg, head)
    if len(path) > 1:
        if not isinstance(cur, Config):
            raise ConfigError(f"config key {full!r}: {head!r} has no sub-fields")
        return dataclasses.replace(cfg, **{head: _override_one(cur, path[1:], raw, full)})
    if isinstance(cur, Config):
        raise ConfigError(f"config key {full!r} is a section; set one of its fields")
    t = typing.get_type_hints(type(cfg))[head]
    return dataclasses.replace(cfg, **{head: parse_value(raw, t, full)})


HASH_NEUTRAL = {"TrainConfig": {"snapshot_every": 0, "ema_decay": 0.0, "gradient_checkpointing": False,
                                "normalizer": "data"},
                "ImprintConfig": {"key": "", "extra_secrets": [], "cross_fraction": 0.5, "extra_carriers": []},
                "GuardConfig": {"carrier_key": ""}, "InvarianceConfig": {"secret": "leaked"},
                "DistillConfig": {"student": "self", "own_data": False}, "QuantizeConfig": {"quant_type": "nf4"}, "VerifyConfig": {"alpha": 1e-6, "evidence_frames": 50, "align": True,
                                                                          "remote_timeout_s": 300.0},
                "DataConfig": {"path": ""}, "ModelConfig": {"views": 2, "flow_steps": 10, "expert_layers": 2, "expert_width": 0, "num_kv_heads": 0}}
"""Fields added after cache names (and the shipped base and task models' names) were fixed, which do not change
what is computed: left out of the hash at their default, so that those names stay the same."""


HASH_FIXED = {"TrainConfig": {"precision": "bf16"}, "CotrainConfig": {"precision": "bf16"},
              "BehaviorConfig": {"precision": "bf16"}}
"""Fields hashed as one fixed value whatever they are set to: precision ('auto', 'bf16' or 'fp32') changes the
arithmetic, not what is trained, and must never change a cache name (the shipped base and task models were
named when 'bf16' was the default)."""


def hash_view(x):
    if isinstance(x, dict):
        drop = HASH_NEUTRAL.get(x.get("_type"), {})
        fixed = HASH_FIXED.get(x.get("_type"), {})
        return {k: fixed.get(k, hash_view(v)) for k, v in x.items() if not (k in drop and v == drop[k])}
    if isinstance(x, list):
        return [hash_view(v) for v in x]
    return x


def config_hash(*parts: Config) -> str:
    """Short stable hash of configs: names cache entries so a changed config never reuses stale data."""
    blob = json.dumps([hash_view(p.to_dict()) for p in parts], sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:10]
