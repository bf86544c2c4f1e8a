"""Conventional ownership-verification baselines (the paper's Appendix D), behind a registry: one folder per
method (``<name with _>/method.py``), each a :class:`Baseline` with its own validated config."""

from __future__ import annotations

import importlib
from typing import Callable, Sequence

from guardvla.baselines.base import Baseline, BaselineConfig, query_frames
from guardvla.config import ConfigError, apply_overrides
from guardvla.lookup import check_name, plugin_folders

_BASELINES: dict[str, tuple[type[Baseline], type[BaselineConfig]]] = {}


def register_baseline(name: str, config_cls: type[BaselineConfig]) -> Callable[[type[Baseline]], type[Baseline]]:
    def deco(cls: type[Baseline]) -> type[Baseline]:
        cls.name = name
        _BASELINES[name] = (cls, config_cls)
        return cls

    return deco


def available_baselines() -> list[str]:
    return plugin_folders(__file__, "method")


def _load(name: str) -> tuple[type[Baseline], type[BaselineConfig]]:
    check_name("baseline", name, available_baselines())
    importlib.import_module(f"guardvla.baselines.{name.replace('-', '_')}.method")
    return _BASELINES[name]


def create_baseline(name: str, options: Sequence[str] = ()) -> Baseline:
    """Baseline ``name`` with its config's ``options`` ('field=value') applied."""
    cls, cfg_cls = _load(name)
    cfg = apply_overrides(cfg_cls(), list(options))
    if not isinstance(cfg, cfg_cls):
        raise ConfigError(f"baseline {name!r} takes a {cfg_cls.__name__}")
    return cls(cfg)


__all__ = ["Baseline", "BaselineConfig", "register_baseline", "available_baselines", "create_baseline",
           "query_frames"]
