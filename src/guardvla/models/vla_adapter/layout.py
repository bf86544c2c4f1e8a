"""VLA-Adapter's published checkpoint folder <-> a ``vla-adapter`` VLA.

The same Prismatic layout as OpenVLA-OFT (guardvla/models/openvla_oft/layout.py: config.json with model_type
'openvla', safetensors, DDP-prefixed ``action_head--*checkpoint.pt`` and ``proprio_projector--*checkpoint.pt``,
dataset_statistics.json, tokenizer.json), with a Qwen2 LLM (``llm_backbone_id`` 'qwen25-...'; tied embeddings,
so no ``lm_head`` in the files), the 64 ``action_queries`` and the Pro head (one bridge block per LLM layer).
"""

from __future__ import annotations

import json
from pathlib import Path

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.models import family_class
from guardvla.models.config import ModelConfig
from guardvla.models.openvla_oft import layout as prismatic

PREFIXES = (("vision_backbone.", "vision."), ("language_model.model.", "llm."), ("projector.", "projector."),
            ("action_queries.", "action_queries."))


def is_layout(folder: Path) -> bool:
    hf = prismatic.prismatic_config(folder)
    return hf is not None and str(hf.get("llm_backbone_id", "")).startswith("qwen")


def model_config(folder: str | Path, views: int = 2, chunk_size: int = 8, max_text_len: int = 96,
                 state: dict | None = None):
    """(the ModelConfig, the arch record) a VLA-Adapter folder implies (no weights loaded without ``state``)."""

    folder = Path(folder)
    if not is_layout(folder):
        raise GuardVLAError(f"{folder} is not a VLA-Adapter checkpoint (Prismatic config.json with a Qwen LLM)")
    hf = json.loads((folder / "config.json").read_text())
    state = state if state is not None else prismatic.read_state(folder, PREFIXES, shapes_only=True)
    if any(k.startswith("action_head.model.mlp_resnet_blocks.0.k_proj") for k in state):
        raise GuardVLAError(f"{folder}: the head is VLA-Adapter's original (non-Pro) version, which is not read yet")
    arch = prismatic.infer_arch(hf, state)
    text = arch["text_config"]
    arch["num_queries"] = int(state["action_queries.weight"].shape[0])
    if arch["head_blocks"] != text["num_hidden_layers"]:
        raise GuardVLAError(f"{folder}: the head has {arch['head_blocks']} blocks for {text['num_hidden_layers']} "
                            "LLM layers (VLA-Adapter reads one layer per block)")
    arch["stop_id"] = int(hf.get("stop_token_id", 2))
    arch["num_task_tokens"] = views * (arch["image_size"] // arch["featurizer"]["patch"]) ** 2
    cfg = ModelConfig(family="vla-adapter", image_size=arch["image_size"], vision="fused-vit",
                      vision_width=arch["featurizer"]["width"], vision_layers=arch["featurizer"]["depth"],
                      patch_size=arch["featurizer"]["patch"], hidden_size=text["hidden_size"],
                      num_layers=text["num_hidden_layers"], num_heads=text["num_attention_heads"],
                      num_kv_heads=text.get("num_key_value_heads", 0) or 0,
                      intermediate_size=text["intermediate_size"], max_text_len=max_text_len,
                      vocab_size=max(text["vocab_size"], 260), chunk_size=chunk_size,
                      projector_hidden=arch["projector_dims"][0], head_hidden=text["hidden_size"], views=views)
    return cfg, arch


def load(folder: str | Path, views: int = 2, chunk_size: int = 8, max_text_len: int = 96, dataset: str | None = None):
    """A VLA-Adapter folder as a ``vla-adapter`` VLA (``views``, ``chunk_size``, ``dataset``: as openvla-oft's)."""

    folder = Path(folder)
    if not is_layout(folder):
        raise GuardVLAError(f"{folder} is not a VLA-Adapter checkpoint (Prismatic config.json with a Qwen LLM)")
    if not (folder / "tokenizer.json").is_file():
        raise GuardVLAError(f"{folder}: no tokenizer.json (the fast tokenizer file of the checkpoint)")
    state = prismatic.read_state(folder, PREFIXES)
    cfg, arch = model_config(folder, views, chunk_size, max_text_len, state=state)
    cls = family_class("vla-adapter")
    model = cls(cfg, cls.load_tokenizer(folder, arch), prismatic.read_normalizer(folder, dataset), arch=arch)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise GuardVLAError(f"{folder}: the tensors do not fit the inferred model (missing {missing[:3]}, "
                            f"unexpected {unexpected[:3]})")
    if K.ACTION_DIM * cfg.hidden_size != model.action_head.model.fc1.in_features:
        raise GuardVLAError(f"{folder}: the head's input is not {K.ACTION_DIM} x the LLM width")
    return model


def export(model, folder: str | Path, step: str = "guardvla") -> Path:
    """Write ``model`` (a vla-adapter VLA) in VLA-Adapter's layout."""
    return prismatic.export(model, folder, step, prefixes=PREFIXES, family="vla-adapter")
