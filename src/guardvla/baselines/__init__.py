"""Conventional ownership-verification baselines (the paper's Appendix D), behind a registry: one folder per
method (``<name with _>/method.py``), each a :class:`Baseline` with its own validated config."""

from __future__ import annotations

from typing import Sequence

from guardvla.baselines.base import Baseline, BaselineConfig, query_frames
from guardvla.config import ConfigError, apply_overrides
from guardvla.plugins import PluginRegistry


BASELINES = PluginRegistry("baseline", __file__, "guardvla.baselines", "method")
register_baseline = BASELINES.register  # @register_baseline("<name>", <its BaselineConfig subclass>)
available_baselines = BASELINES.names
_load = BASELINES.load


def create_baseline(name: str, options: Sequence[str] = ()) -> Baseline:
    """Baseline ``name`` with its config's ``options`` ('field=value') applied."""
    cls, cfg_cls = _load(name)
    cfg = apply_overrides(cfg_cls(), list(options))
    if not isinstance(cfg, cfg_cls):
        raise ConfigError(f"baseline {name!r} takes a {cfg_cls.__name__}")
    return cls(cfg)


__all__ = ["Baseline", "BaselineConfig", "register_baseline", "available_baselines", "create_baseline",
           "query_frames"]
