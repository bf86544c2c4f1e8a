"""Compact VLA families behind a registry.

A family is a folder ``guardvla/models/<name with _>/`` whose ``modeling.py`` defines a :class:`VLA` subclass
decorated with ``@register_family("<name>")``. ``available_families()`` finds the folders, so adding a family
means adding a folder; it is imported only when used.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable

from guardvla.config import GuardVLAError
from guardvla.data.normalize import Normalizer
from guardvla.lookup import check_name, plugin_folders
from guardvla.models.base import VLA, LLMOutput, read_checkpoint_meta
from guardvla.models.config import ModelConfig
from guardvla.models.tokenizer import InstructionTokenizer

_FAMILIES: dict[str, type[VLA]] = {}


def register_family(name: str) -> Callable[[type[VLA]], type[VLA]]:
    def deco(cls: type[VLA]) -> type[VLA]:
        cls.family = name
        _FAMILIES[name] = cls
        return cls

    return deco


def available_families() -> list[str]:
    return plugin_folders(__file__, "modeling")


def family_class(name: str) -> type[VLA]:
    check_name("model family", name, available_families())
    importlib.import_module(f"guardvla.models.{name.replace('-', '_')}.modeling")
    return _FAMILIES[name]


def create_model(cfg: ModelConfig, corpus: list[str], normalizer: Normalizer | None = None) -> VLA:
    """A randomly initialised model of ``cfg.family`` with a tokenizer trained on ``corpus``."""
    cls = family_class(cfg.family)
    tok = InstructionTokenizer.train(corpus, vocab_size=cfg.vocab_size)
    return cls(cfg, tok, normalizer)


def from_pretrained(folder: str | Path, family: str | None = None) -> VLA:
    """Load a checkpoint written by ``save_pretrained``; ``family`` (if given) must match the checkpoint's."""
    from safetensors.torch import load_file

    from guardvla.models.base import WEIGHTS_FILE

    folder = Path(folder)
    meta = read_checkpoint_meta(folder)
    if family is not None and meta["family"] != family:
        raise GuardVLAError(f"checkpoint {folder} is a {meta['family']!r} model, expected {family!r}")
    cfg = ModelConfig.from_dict(meta["model"])
    cls = family_class(meta["family"])
    norm = Normalizer.from_dict(meta["normalizer"]) if meta.get("normalizer") else None
    model = cls(cfg, InstructionTokenizer.load(folder), norm)
    state = load_file(str(folder / WEIGHTS_FILE))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise GuardVLAError(f"checkpoint {folder} does not fit its config (missing {missing[:3]}, unexpected {unexpected[:3]})")
    return model


__all__ = ["VLA", "LLMOutput", "ModelConfig", "register_family", "available_families", "family_class",
           "create_model", "from_pretrained"]
