"""Watermark carriers behind a registry: one folder per carrier (``<name with _>/carrier.py``)."""

from __future__ import annotations

import importlib
from typing import Callable

from guardvla.carriers.base import Carrier, CarrierConfig
from guardvla.config import ConfigError
from guardvla.lookup import check_name, plugin_folders

_CARRIERS: dict[str, tuple[type[Carrier], type[CarrierConfig]]] = {}


def register_carrier(name: str, config_cls: type[CarrierConfig]) -> Callable[[type[Carrier]], type[Carrier]]:
    def deco(cls: type[Carrier]) -> type[Carrier]:
        cls.name = name
        _CARRIERS[name] = (cls, config_cls)
        return cls

    return deco


def available_carriers() -> list[str]:
    return plugin_folders(__file__, "carrier")


def _load(name: str) -> tuple[type[Carrier], type[CarrierConfig]]:
    check_name("carrier", name, available_carriers())
    importlib.import_module(f"guardvla.carriers.{name.replace('-', '_')}.carrier")
    return _CARRIERS[name]


def carrier_class(name: str) -> type[Carrier]:
    return _load(name)[0]


def carrier_config(name: str, **fields) -> CarrierConfig:
    """The default config of carrier ``name`` with ``fields`` changed."""
    return _load(name)[1](**fields)


def carrier_from_record(name: str, config: dict) -> Carrier:
    """The carrier a key recorded: its name and its config's ``to_dict()``."""
    return create_carrier(name, _load(name)[1].from_dict(config))


def create_carrier(name: str, cfg: CarrierConfig | None = None, **fields) -> Carrier:
    cls, cfg_cls = _load(name)
    cfg = cfg if cfg is not None else cfg_cls(**fields)
    if not isinstance(cfg, cfg_cls):
        raise ConfigError(f"carrier {name!r} takes a {cfg_cls.__name__}, got {type(cfg).__name__}")
    return cls(cfg)


__all__ = ["Carrier", "CarrierConfig", "register_carrier", "available_carriers", "carrier_class", "carrier_config",
           "create_carrier"]
