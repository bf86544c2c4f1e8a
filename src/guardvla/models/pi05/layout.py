"""openpi's PyTorch pi0.5 checkpoint folder <-> a ``pi05`` VLA.

The folder openpi's converter writes (and LeRobot's pi05 policy, whose keys carry a leading ``model.``)::

    config.json        action_dim, action_horizon, paligemma_variant, action_expert_variant, precision
    model.safetensors  paligemma_with_expert.paligemma.model.{vision_tower.vision_model.*, multi_modal_projector.*,
                       language_model.*}, paligemma_with_expert.paligemma.lm_head.weight (tied with embed_tokens:
                       one of the two names), paligemma_with_expert.gemma_expert.model.* (adaptive norms:
                       ``*.dense``), action_in_proj, action_out_proj, time_mlp_in, time_mlp_out
    assets/<id>/norm_stats.json   {"norm_stats": {"state": {q01, q99, ...}, "actions": {...}}} (quantile norm)
    tokenizer.json     the PaliGemma tokenizer in the fast format (openpi loads its SentencePiece model from
                       elsewhere; convert it once and put it here)

Sizes come from the tensors; head counts from the Gemma variants (8 query heads, 1 KV head) unless config.json
gives ``num_heads`` / ``num_kv_heads`` per stream. pi0 checkpoints (state_proj, action_time_mlp_*) are refused.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.data.normalize import Normalizer
from guardvla.io import atomic_save, atomic_write_json
from guardvla.models import family_class
from guardvla.models.config import ModelConfig
from guardvla.models.openvla_oft.layout import header_shapes

P = "paligemma_with_expert."
PREFIXES = ((P + "paligemma.model.vision_tower.vision_model.", "vision.tower."),
            (P + "paligemma.model.multi_modal_projector.", "projector."),
            (P + "paligemma.model.language_model.", "llm."),
            (P + "paligemma.lm_head.weight", "llm.embed_tokens.weight"),
            (P + "gemma_expert.model.", "action_head.model."),
            (P + "gemma_expert.lm_head.weight", "action_head.expert_lm_head"),
            ("action_in_proj.", "action_head.action_in_proj."), ("action_out_proj.", "action_head.action_out_proj."),
            ("time_mlp_in.", "action_head.time_mlp_in."), ("time_mlp_out.", "action_head.time_mlp_out."))
VARIANT_HEADS = {"gemma_2b": (8, 1), "gemma_300m": (8, 1), "gemma_2b_lora": (8, 1), "gemma_300m_lora": (8, 1)}


def is_layout(folder: Path) -> bool:
    p = Path(folder) / "config.json"
    if not p.is_file():
        return False
    try:
        c = json.loads(p.read_text())
    except json.JSONDecodeError:
        return False
    return "paligemma_variant" in c or c.get("type") == "pi05"


def read_state(folder: Path, shapes_only: bool = False) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The tensors under GuardVLA's names (``shapes_only``: as meta tensors), and how the file named the tied
    embedding."""
    from safetensors.torch import load_file

    path = Path(folder) / "model.safetensors"
    if not path.is_file():
        raise GuardVLAError(f"{folder}: no model.safetensors")
    raw = header_shapes(path) if shapes_only else load_file(str(path))
    if all(k.startswith("model.") for k in raw):  # LeRobot's policy wraps the same tensors in ``model``
        raw = {k[len("model."):]: v for k, v in raw.items()}
    if any(k.startswith(("state_proj.", "action_time_mlp_in.")) for k in raw):
        raise GuardVLAError(f"{folder}: a pi0 checkpoint (state_proj, action_time_mlp_*); only pi0.5 is read")
    out: dict[str, torch.Tensor] = {}
    names = {"embedding": None}
    for k, v in raw.items():
        for src, dst in PREFIXES:
            if k.startswith(src):
                key = dst + k[len(src):]
                if key == "llm.embed_tokens.weight":
                    names["embedding"] = k
                    if key in out:  # both names saved: they are the same tensor
                        continue
                out[key] = v
                break
        else:
            raise GuardVLAError(f"{folder}: unexpected tensor {k!r}")
    if names["embedding"] is None:
        raise GuardVLAError(f"{folder}: no embed_tokens or lm_head weight for the VLM")
    return out, names


def _stream(state: dict[str, torch.Tensor], prefix: str, heads_kv: tuple[int, int]) -> dict[str, Any]:
    q, k = state[f"{prefix}layers.0.self_attn.q_proj.weight"], state[f"{prefix}layers.0.self_attn.k_proj.weight"]
    heads, kv = heads_kv
    hd = k.shape[0] // kv
    if q.shape[0] % hd:
        raise GuardVLAError(f"{prefix}: q_proj rows {q.shape[0]} are not a multiple of the head size {hd}")
    return {"width": int(q.shape[1]), "heads": int(q.shape[0] // hd), "kv_heads": kv, "head_dim": int(hd),
            "depth": len({key[len(prefix) + 7:].split(".")[0] for key in state if key.startswith(prefix + "layers.")}),
            "mlp_hidden": int(state[f"{prefix}layers.0.mlp.gate_proj.weight"].shape[0])}


def infer_arch(cfg: dict[str, Any], state: dict[str, torch.Tensor]) -> dict[str, Any]:
    pe = state["vision.tower.embeddings.patch_embedding.weight"]
    npos = int(state["vision.tower.embeddings.position_embedding.weight"].shape[0])
    vision = {"width": int(pe.shape[0]), "patch": int(pe.shape[-1]), "image_size": int(math.isqrt(npos)) * int(pe.shape[-1]),
              "depth": len({k.split(".")[4] for k in state if k.startswith("vision.tower.encoder.layers.")}),
              "mlp_hidden": int(state["vision.tower.encoder.layers.0.mlp.fc1.weight"].shape[0])}
    vlm = _stream(state, "llm.", (cfg.get("num_heads", 8), cfg.get("num_kv_heads",
                                                                   VARIANT_HEADS.get(cfg.get("paligemma_variant"), (8, 1))[1])))
    vlm["vocab_size"] = int(state["llm.embed_tokens.weight"].shape[0])
    expert = _stream(state, "action_head.model.", (8, cfg.get("expert_num_kv_heads",
                                                              VARIANT_HEADS.get(cfg.get("action_expert_variant"), (8, 1))[1])))
    if "action_head.model.layers.0.input_layernorm.dense.weight" not in state:
        raise GuardVLAError("the expert's norms have no adaptive ``dense`` weights: not a pi0.5 expert")
    return {"vision": vision, "vlm": vlm, "expert": expert,
            "action_dim": int(state["action_head.action_in_proj.weight"].shape[1]),
            "expert_lm_head": "action_head.expert_lm_head" in state, "config": cfg}


def read_normalizer(folder: Path) -> Normalizer | None:
    """Quantile normalisation (openpi's for pi0.5): actions from q01..q99 to -1..1, the state the same way."""
    found = sorted((Path(folder) / "assets").glob("*/norm_stats.json"))
    if not found:
        return None
    ns = json.loads(found[0].read_text())["norm_stats"]
    a, s = ns["actions"], ns["state"]
    lo, hi = list(a["q01"][: K.ACTION_DIM]), list(a["q99"][: K.ACTION_DIM])
    if len(lo) < K.ACTION_DIM:
        raise GuardVLAError(f"{found[0]}: {len(lo)}-D actions, GuardVLA's envs use {K.ACTION_DIM}-D")
    q01, q99 = s["q01"][: K.PROPRIO_DIM], s["q99"][: K.PROPRIO_DIM]
    mean = [(x + y) / 2 for x, y in zip(q01, q99)]
    std = [max((y - x) / 2, 1e-8) for x, y in zip(q01, q99)]
    return Normalizer(tuple(lo), tuple(hi), tuple(mean), tuple(std))


def model_config(folder: str | Path, views: int = 2, max_text_len: int = 48, state: dict | None = None,
                 names: dict | None = None):
    """(the ModelConfig, the arch record) a pi0.5 folder implies (no weights loaded without ``state``)."""

    folder = Path(folder)
    if not is_layout(folder):
        raise GuardVLAError(f"{folder} is not an openpi pi0.5 checkpoint (config.json with paligemma_variant)")
    cfg = json.loads((folder / "config.json").read_text())
    if state is None:
        state, names = read_state(folder, shapes_only=True)
    arch = infer_arch(cfg, state)
    arch["embedding_name"] = (names or {}).get("embedding")
    v, e = arch["vlm"], arch["expert"]
    mc = ModelConfig(family="pi05", image_size=arch["vision"]["image_size"], vision="siglip",
                     vision_width=arch["vision"]["width"], vision_layers=arch["vision"]["depth"],
                     patch_size=arch["vision"]["patch"], hidden_size=v["width"], num_layers=v["depth"],
                     num_heads=v["heads"], num_kv_heads=v["kv_heads"], intermediate_size=v["mlp_hidden"],
                     max_text_len=max_text_len, vocab_size=max(v["vocab_size"], 260),
                     chunk_size=int(cfg.get("action_horizon", cfg.get("chunk_size", 50))),
                     projector_hidden=v["width"], head_hidden=e["mlp_hidden"], expert_layers=e["depth"],
                     expert_width=e["width"], views=views)
    return mc, arch


def load(folder: str | Path, views: int = 2, max_text_len: int = 48):
    """An openpi pi0.5 folder as a ``pi05`` VLA (``views``: the cameras given, in GuardVLA's view order)."""

    folder = Path(folder)
    if not is_layout(folder):
        raise GuardVLAError(f"{folder} is not an openpi pi0.5 checkpoint (config.json with paligemma_variant)")
    if not (folder / "tokenizer.json").is_file():
        raise GuardVLAError(f"{folder}: no tokenizer.json (convert the PaliGemma tokenizer to the fast format)")
    state, names = read_state(folder)
    mc, arch = model_config(folder, views, max_text_len, state=state, names=names)
    cls = family_class("pi05")
    model = cls(mc, cls.load_tokenizer(folder, arch), read_normalizer(folder), arch=arch)
    if arch["expert_lm_head"]:  # saved by openpi, unused by the forward pass: kept for export
        model.action_head.register_buffer("expert_lm_head", torch.empty_like(state["action_head.expert_lm_head"]))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise GuardVLAError(f"{folder}: the tensors do not fit the inferred model (missing {missing[:3]}, "
                            f"unexpected {unexpected[:3]})")
    return model


def export(model, folder: str | Path) -> Path:
    """Write ``model`` (a pi05 VLA) in openpi's PyTorch layout (the tied embedding under the name it was read by)."""
    from safetensors.torch import save_file

    if model.family != "pi05":
        raise GuardVLAError(f"only pi05 models export to openpi's layout (this one is {model.family!r})")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {}
    for k, v in model.state_dict().items():
        if k == "llm.embed_tokens.weight":
            tensors[model.arch["embedding_name"]] = v.detach().contiguous().cpu()
            continue
        src, dst = next((s, d) for s, d in PREFIXES if k.startswith(d) and d != "llm.embed_tokens.weight")
        tensors[src + k[len(dst):]] = v.detach().contiguous().cpu()
    atomic_save(folder / "model.safetensors", lambda tmp: save_file(tensors, str(tmp)), suffix=".safetensors")
    atomic_write_json(folder / "config.json", model.arch["config"])
    n = model.normalizer
    if n is not None:
        (folder / "assets" / "guardvla").mkdir(parents=True, exist_ok=True)
        q01 = [m - s for m, s in zip(n.proprio_mean, n.proprio_std)]
        q99 = [m + s for m, s in zip(n.proprio_mean, n.proprio_std)]
        atomic_write_json(folder / "assets" / "guardvla" / "norm_stats.json", {"norm_stats": {
            "state": {"q01": q01, "q99": q99}, "actions": {"q01": list(n.action_low), "q99": list(n.action_high)}}})
    model.tokenizer._tok.save(str(folder / "tokenizer.json"))
    return folder
