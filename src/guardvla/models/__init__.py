"""Compact VLA families behind a registry.

A family is a folder ``guardvla/models/<name with _>/`` whose ``modeling.py`` defines a :class:`VLA` subclass
decorated with ``@register_family("<name>")``. ``available_families()`` finds the folders, so adding a family
means adding a folder; it is imported only when used.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import torch

from guardvla.config import GuardVLAError
from guardvla.data.normalize import Normalizer
from guardvla.io import readable
from guardvla.plugins import PluginRegistry, plugin_folders
from guardvla.models.base import VLA, WEIGHTS_FILE, LLMOutput, read_checkpoint_meta
from guardvla.models.config import ModelConfig
from guardvla.models.tokenizer import InstructionTokenizer

FAMILIES = PluginRegistry("model family", __file__, "guardvla.models", "modeling", attribute="family")
register_family = FAMILIES.register  # @register_family("<name>") on a VLA subclass
available_families = FAMILIES.names


def family_class(name: str) -> type[VLA]:
    return FAMILIES.load(name)[0]


def create_model(cfg: ModelConfig, corpus: list[str], normalizer: Normalizer | None = None) -> VLA:
    """A randomly initialised model of ``cfg.family`` with a tokenizer trained on ``corpus``."""
    cls = family_class(cfg.family)
    tok = InstructionTokenizer.train(corpus, vocab_size=cfg.vocab_size)
    return cls(cfg, tok, normalizer)


def external_layout(folder: str | Path):
    """The layout module (``guardvla/models/<family>/layout.py``) of a folder in another project's published
    checkpoint layout, or None (a GuardVLA checkpoint, or nothing known)."""
    p = Path(folder) / "config.json"
    if not p.is_file():
        return None
    try:
        if "family" in json.loads(p.read_text()):
            return None
    except json.JSONDecodeError:
        return None
    for name in plugin_folders(__file__, "layout"):
        mod = importlib.import_module(f"guardvla.models.{name.replace('-', '_')}.layout")
        if mod.is_layout(Path(folder)):
            return mod
    return None


def checkpoint_model_config(folder: str | Path) -> ModelConfig:
    """The model config of a checkpoint folder (GuardVLA's or a published layout's) without loading its weights
    (a layout reads the tensors' shapes from the files' headers)."""
    folder = Path(folder)
    layout = external_layout(folder)
    if layout is not None:
        return layout.model_config(folder)[0]
    return ModelConfig.from_dict(read_checkpoint_meta(folder)["model"])


def from_pretrained(folder: str | Path, family: str | None = None) -> VLA:
    """Load a checkpoint written by ``save_pretrained``, or one in a published layout that a family reads (an
    OpenVLA-OFT folder, guardvla/models/openvla_oft/layout.py); ``family`` (if given) must match."""
    from safetensors.torch import load_file

    folder = Path(folder)
    with readable(f"checkpoint {folder}"):
        layout = external_layout(folder)
        if layout is not None:
            model = layout.load(folder)
            if family is not None and model.family != family:
                raise GuardVLAError(f"checkpoint {folder} is a {model.family!r} model, expected {family!r}")
            return model
        meta = read_checkpoint_meta(folder)
        if family is not None and meta["family"] != family:
            raise GuardVLAError(f"checkpoint {folder} is a {meta['family']!r} model, expected {family!r}")
        cfg = ModelConfig.from_dict(meta["model"])
        cls = family_class(meta["family"])
        norm = Normalizer.from_dict(meta["normalizer"]) if meta.get("normalizer") else None
        arch = meta.get("arch")
        model = cls(cfg, cls.load_tokenizer(folder, arch), norm, arch=arch)
        state = load_file(str(folder / WEIGHTS_FILE))
        own = model.state_dict()
        kinds = [n for n, t in state.items() if n in own and t.is_floating_point() != own[n].is_floating_point()]
        if kinds:
            raise GuardVLAError(f"checkpoint {folder}: {kinds[0]} is stored as {state[kinds[0]].dtype}, the model "
                                f"holds {own[kinds[0]].dtype}")
        missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise GuardVLAError(f"checkpoint {folder} does not fit its config (missing {missing[:3]}, unexpected {unexpected[:3]})")
    bad = [n for n, t in state.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        raise GuardVLAError(f"checkpoint {folder} has non-finite weights ({', '.join(bad[:3])})")
    return model


__all__ = ["VLA", "LLMOutput", "ModelConfig", "register_family", "available_families", "family_class",
           "create_model", "from_pretrained", "checkpoint_model_config"]
