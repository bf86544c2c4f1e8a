"""Post-release attacks behind a registry: one folder per attack (``<name with _>/attack.py``)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path
from typing import Sequence

from guardvla.attacks.base import RECORDED_SINCE, Attack, AttackConfig, AttackContext, attack_record, timed_apply
from guardvla.config import ConfigError, apply_overrides, hash_view
from guardvla.io import atomic_write_json
from guardvla.plugins import PluginRegistry
from guardvla.models import from_pretrained


ATTACKS = PluginRegistry("attack", __file__, "guardvla.attacks", "attack")
register_attack = ATTACKS.register  # @register_attack("<name>", <its AttackConfig subclass>)
available_attacks = ATTACKS.names
_load = ATTACKS.load


def attack_config(name: str, options: Sequence[str] = ()) -> AttackConfig:
    """The config of attack ``name`` with ``options`` ('field=value') applied."""
    return apply_overrides(_load(name)[1](), list(options))


def create_attack(name: str, cfg: AttackConfig | None = None) -> Attack:
    cls, cfg_cls = _load(name)
    cfg = cfg if cfg is not None else cfg_cls()
    if not isinstance(cfg, cfg_cls):
        raise ConfigError(f"attack {name!r} takes a {cfg_cls.__name__}, got {type(cfg).__name__}")
    return cls(cfg)


def attack_digest(attack: Attack) -> str:
    """Names an attack's settings in folder names (fields added later, at their neutral default, leave it as it
    was, so earlier attacked folders and their caches keep their names)."""

    return hashlib.sha256(json.dumps(hash_view(attack.cfg.to_dict()), sort_keys=True).encode()).hexdigest()[:8]


def run_attack(attack: Attack, source: str | Path, out: str | Path, ctx: AttackContext | None = None) -> dict:
    """Attack the checkpoint ``source`` into ``out/final`` with ``out/attack.json``; reuse a finished one."""

    out = Path(out)
    record = attack_record(attack, Path(source), ctx.key if ctx else None)
    done = out / "attack.json"
    if done.is_file() and (out / "final").is_dir():
        old = json.loads(done.read_text())
        if all(old.get(k) == v for k, v in record.items() if k in old or k not in RECORDED_SINCE):
            return old
    model = from_pretrained(source)
    ctx = dataclasses.replace(ctx or AttackContext(), source=Path(source), workdir=out / "work")
    model, seconds = timed_apply(attack, model, ctx)
    for stale in out.glob("observed*"):  # rollouts and scores of the model this one replaces (cached by path)
        shutil.rmtree(stale)
    model.save_pretrained(out / "final")
    record.update(checkpoint=str(out / "final"), seconds=seconds, **getattr(attack, "stats", {}))
    atomic_write_json(done, record)
    return record


__all__ = ["Attack", "AttackConfig", "AttackContext", "register_attack", "available_attacks", "attack_config",
           "create_attack", "run_attack", "attack_digest"]
