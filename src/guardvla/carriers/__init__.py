"""Watermark carriers behind a registry: one folder per carrier (``<name with _>/carrier.py``)."""

from __future__ import annotations

import difflib
import importlib
import pkgutil
from pathlib import Path
from typing import Callable

from guardvla.carriers.base import Carrier, CarrierConfig
from guardvla.config import ConfigError

_CARRIERS: dict[str, tuple[type[Carrier], type[CarrierConfig]]] = {}


def register_carrier(name: str, config_cls: type[CarrierConfig]) -> Callable[[type[Carrier]], type[Carrier]]:
    def deco(cls: type[Carrier]) -> type[Carrier]:
        cls.name = name
        _CARRIERS[name] = (cls, config_cls)
        return cls

    return deco


def available_carriers() -> list[str]:
    here = Path(__file__).parent
    return sorted(m.name.replace("_", "-") for m in pkgutil.iter_modules([str(here)])
                  if m.ispkg and (here / m.name / "carrier.py").is_file())


def _load(name: str) -> tuple[type[Carrier], type[CarrierConfig]]:
    known = available_carriers()
    if name not in known:
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"unknown carrier {name!r}{hint} (known: {', '.join(known)})")
    importlib.import_module(f"guardvla.carriers.{name.replace('-', '_')}.carrier")
    return _CARRIERS[name]


def carrier_config(name: str, **fields) -> CarrierConfig:
    """The default config of carrier ``name`` with ``fields`` changed."""
    return _load(name)[1](**fields)


def create_carrier(name: str, cfg: CarrierConfig | None = None, **fields) -> Carrier:
    cls, cfg_cls = _load(name)
    cfg = cfg if cfg is not None else cfg_cls(**fields)
    if not isinstance(cfg, cfg_cls):
        raise ConfigError(f"carrier {name!r} takes a {cfg_cls.__name__}, got {type(cfg).__name__}")
    return cls(cfg)


__all__ = ["Carrier", "CarrierConfig", "register_carrier", "available_carriers", "carrier_config", "create_carrier"]
