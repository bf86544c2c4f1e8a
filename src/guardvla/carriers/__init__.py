"""Watermark carriers behind a registry: one folder per carrier (``<name with _>/carrier.py``)."""

from __future__ import annotations

from guardvla.carriers.base import Carrier, CarrierConfig
from guardvla.config import ConfigError
from guardvla.plugins import PluginRegistry


CARRIERS = PluginRegistry("carrier", __file__, "guardvla.carriers", "carrier")
register_carrier = CARRIERS.register  # @register_carrier("<name>", <its CarrierConfig subclass>)
available_carriers = CARRIERS.names
_load = CARRIERS.load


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
