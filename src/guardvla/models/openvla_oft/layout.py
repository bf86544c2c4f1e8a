"""OpenVLA-OFT's published checkpoint folder <-> an ``openvla-oft`` VLA.

A fine-tuned OFT folder (openvla-oft's ``save_training_checkpoint``, LoRA merged) holds::

    config.json                          model_type "openvla": vision/LLM backbone ids, image_sizes, text_config
    model.safetensors | model-0000i-of-0000n.safetensors + model.safetensors.index.json
                                         vision_backbone.{featurizer,fused_featurizer}.*, projector.fc{1,2,3}.*,
                                         language_model.{model.*, lm_head.weight}
    action_head--<step>_checkpoint.pt    the L1 head's state dict, keys ``module.model.*`` (saved from DDP)
    proprio_projector--<step>_checkpoint.pt   ``module.fc1/fc2``
    dataset_statistics.json              {dataset: {action: {q01, q99, mask, ...}, proprio: {q01, q99, ...}}}
    tokenizer.json                       the Llama tokenizer (fast format)

``load`` infers every size from the tensors' shapes, requires each tensor to be used exactly once, and returns a
model that protect, cotrain, verify and the attacks take like any other (it saves in GuardVLA's format, with the
inferred ``arch``). ``export`` writes a model back into this layout, so a protected model is released the way
OFT users load it. Not read: a bare ``lora_adapter/`` (merge it first), diffusion or FiLM components.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.data.normalize import Normalizer
from guardvla.io import atomic_save, atomic_write_json
from guardvla.models import family_class
from guardvla.models.config import ModelConfig

PREFIXES = (("vision_backbone.", "vision."), ("language_model.", "llm."), ("projector.", "projector."))
"""Published key prefix -> GuardVLA module (the rest of every key is the same)."""
COMPONENTS = (("action_head", "action_head."), ("proprio_projector", "proprio_projector."))
STATS = "dataset_statistics.json"


def prismatic_config(folder: Path) -> dict[str, Any] | None:
    """The config.json of a Prismatic-format folder (model_type 'openvla'), else None."""
    p = Path(folder) / "config.json"
    if not p.is_file():
        return None
    try:
        hf = json.loads(p.read_text())
    except json.JSONDecodeError:
        return None
    return hf if hf.get("model_type") == "openvla" else None


def is_layout(folder: Path) -> bool:
    """OpenVLA-OFT: a Prismatic folder whose LLM is a Llama (VLA-Adapter's Qwen ones are vla_adapter's)."""
    hf = prismatic_config(folder)
    return hf is not None and not str(hf.get("llm_backbone_id", "")).startswith("qwen")


def header_shapes(path: Path) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file as meta tensors (shapes from its header, no weights read)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return {k: torch.empty(f.get_slice(k).get_shape(), device="meta") for k in f.keys()}


def _read_safetensors(folder: Path, shapes_only: bool = False) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    index = folder / "model.safetensors.index.json"
    if index.is_file():
        files = sorted(set(json.loads(index.read_text())["weight_map"].values()))
    elif (folder / "model.safetensors").is_file():
        files = ["model.safetensors"]
    else:
        hint = " (only lora_adapter/ found: merge the adapter into the base weights first)" \
            if (folder / "lora_adapter").is_dir() else ""
        raise GuardVLAError(f"{folder}: no model.safetensors or model.safetensors.index.json{hint}")
    state: dict[str, torch.Tensor] = {}
    for f in files:
        state.update(header_shapes(folder / f) if shapes_only else load_file(str(folder / f)))
    return state


def component_file(folder: Path, name: str) -> Path:
    """The one ``<name>--*checkpoint.pt`` file of the folder (OFT's own lookup rule)."""
    found = [p for p in Path(folder).iterdir() if p.name.startswith(f"{name}--") and "checkpoint" in p.name
             and p.suffix == ".pt"]
    if len(found) != 1:
        raise GuardVLAError(f"{folder}: expected one {name}--*checkpoint.pt file, found {len(found)}"
                            + (f" ({', '.join(sorted(p.name for p in found))})" if found else ""))
    return found[0]


def _strip_module(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k[len("module."):] if k.startswith("module.") else k: v for k, v in state.items()}


def read_state(folder: Path, prefixes=PREFIXES, shapes_only: bool = False) -> dict[str, torch.Tensor]:
    """Every tensor of the folder under GuardVLA's module names (``shapes_only``: as meta tensors)."""
    out: dict[str, torch.Tensor] = {}
    for k, v in _read_safetensors(folder, shapes_only).items():
        for src, dst in prefixes:
            if k.startswith(src):
                out[dst + k[len(src):]] = v
                break
        else:
            raise GuardVLAError(f"{folder}: unexpected tensor {k!r} (expected {', '.join(s for s, _ in prefixes)})")
    for name, dst in COMPONENTS:
        path = component_file(folder, name)
        sd = None
        for mmap in dict.fromkeys((shapes_only, False)):  # mmap needs the zip format; older files load whole
            try:
                sd = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
                break
            except (RuntimeError, OSError, ValueError, EOFError) as e:
                err = str(e).splitlines()[0] if str(e) else type(e).__name__
        if sd is None:
            raise GuardVLAError(f"{path}: not a readable torch state dict ({err})")
        out.update({dst + k: torch.empty(v.shape, device="meta") if shapes_only else v
                    for k, v in _strip_module(sd).items()})
    return out


def _vit_arch(state: dict[str, torch.Tensor], prefix: str, image_size: int) -> dict[str, Any]:
    w = state[f"{prefix}patch_embed.proj.weight"]
    depth = len({k[len(prefix) + len("blocks."):].split(".")[0] for k in state if k.startswith(f"{prefix}blocks.")})
    return {"width": int(w.shape[0]), "patch": int(w.shape[-1]), "depth": depth, "image_size": image_size,
            "mlp_hidden": int(state[f"{prefix}blocks.0.mlp.fc1.weight"].shape[0]),
            "class_token": f"{prefix}cls_token" in state,
            "reg_tokens": int(state[f"{prefix}reg_token"].shape[1]) if f"{prefix}reg_token" in state else 0,
            "pos_len": int(state[f"{prefix}pos_embed"].shape[1]),
            "layer_scale": f"{prefix}blocks.0.ls1.scale_factor" in state,
            "attn_pool": f"{prefix}attn_pool.latent" in state}


def infer_arch(hf: dict[str, Any], state: dict[str, torch.Tensor]) -> dict[str, Any]:
    """The sizes of every part, from the config's text_config and image size and the tensors' shapes."""
    image_size = int((hf.get("image_sizes") or [224])[0])
    arch: dict[str, Any] = {"featurizer": _vit_arch(state, "vision.featurizer.", image_size)}
    if any(k.startswith("vision.fused_featurizer.") for k in state):
        arch["fused_featurizer"] = _vit_arch(state, "vision.fused_featurizer.", image_size)
    n_fc = len({k.split(".")[1] for k in state if k.startswith("projector.fc")})
    arch["projector_dims"] = [int(state[f"projector.fc{i + 1}.weight"].shape[0]) for i in range(n_fc)]
    arch["proprio_dim"] = int(state["proprio_projector.fc1.weight"].shape[1])
    arch["head_blocks"] = len({k.split(".")[3] for k in state if k.startswith("action_head.model.mlp_resnet_blocks.")})
    text = dict(hf.get("text_config") or {})
    if "hidden_size" not in text:
        raise GuardVLAError("config.json has no text_config with the LLM's sizes (hidden_size, num_hidden_layers, ...)")
    text.pop("architectures", None)
    embed = "llm.model.embed_tokens.weight" if "llm.model.embed_tokens.weight" in state else "llm.embed_tokens.weight"
    text["vocab_size"] = int(state[embed].shape[0])
    arch["text_config"] = {k: v for k, v in text.items() if not k.startswith("_")}
    arch["pad_token_id"] = int(hf.get("pad_token_id", 32000))
    arch["image_size"] = image_size
    arch["hf_config"] = hf
    return arch


def read_normalizer(folder: Path, dataset: str | None = None) -> Normalizer | None:
    """Action bounds (q01/q99; dimensions the mask leaves out pass through unchanged) and proprio bounds (as a
    mean/std that maps q01..q99 to -1..1, OFT's proprio normalisation), for the first PROPRIO_DIM entries."""
    p = Path(folder) / STATS
    if not p.is_file():
        return None
    stats = json.loads(p.read_text())
    key = dataset or next(iter(stats))
    if key not in stats:
        raise GuardVLAError(f"{p}: no statistics for {key!r} (it has {sorted(stats)})")
    a, pr = stats[key]["action"], stats[key].get("proprio")
    mask = a.get("mask", [True] * len(a["q01"]))
    lo = [q if m else -1.0 for q, m in zip(a["q01"], mask)]
    hi = [q if m else 1.0 for q, m in zip(a["q99"], mask)]
    if len(lo) != K.ACTION_DIM:
        raise GuardVLAError(f"{p}: {len(lo)}-D actions, GuardVLA's envs use {K.ACTION_DIM}-D")
    if pr is None:
        mean, std = [0.0] * K.PROPRIO_DIM, [1.0] * K.PROPRIO_DIM
    else:
        q01, q99 = pr["q01"][: K.PROPRIO_DIM], pr["q99"][: K.PROPRIO_DIM]
        mean = [(x + y) / 2 for x, y in zip(q01, q99)]
        std = [max((y - x) / 2, 1e-8) for x, y in zip(q01, q99)]
    return Normalizer(tuple(lo), tuple(hi), tuple(mean), tuple(std))


def model_config(folder: str | Path, views: int = 2, chunk_size: int = 8, max_text_len: int = 32,
                 state: dict[str, torch.Tensor] | None = None):
    """(the ModelConfig, the arch record) an OFT folder implies: from config.json and the tensors' shapes
    (read from the files' headers when ``state`` is not given: no weights are loaded)."""

    folder = Path(folder)
    if not is_layout(folder):
        raise GuardVLAError(f"{folder} is not an OpenVLA-OFT checkpoint (config.json with model_type 'openvla')")
    hf = json.loads((folder / "config.json").read_text())
    state = state if state is not None else read_state(folder, shapes_only=True)
    arch = infer_arch(hf, state)
    text = arch["text_config"]
    head_hidden = int(state["action_head.model.fc1.weight"].shape[0])
    cfg = ModelConfig(family="openvla-oft", image_size=arch["image_size"], vision="fused-vit",
                      vision_width=arch["featurizer"]["width"], vision_layers=arch["featurizer"]["depth"],
                      patch_size=arch["featurizer"]["patch"], hidden_size=text["hidden_size"],
                      num_layers=text["num_hidden_layers"], num_heads=text["num_attention_heads"],
                      intermediate_size=text["intermediate_size"], max_text_len=max_text_len,
                      vocab_size=max(text["vocab_size"], 260), chunk_size=chunk_size,
                      projector_hidden=arch["projector_dims"][0], head_hidden=head_hidden, views=views)
    return cfg, arch


def load(folder: str | Path, views: int = 2, chunk_size: int = 8, max_text_len: int = 32, dataset: str | None = None):
    """An OFT folder as an ``openvla-oft`` VLA. Not stored in the folder, so given here: ``views`` (OFT's
    num_images_in_input), ``chunk_size`` (NUM_ACTIONS_CHUNK, 8 for LIBERO), ``dataset`` (the statistics' key)."""

    folder = Path(folder)
    if not is_layout(folder):
        raise GuardVLAError(f"{folder} is not an OpenVLA-OFT checkpoint (config.json with model_type 'openvla')")
    if not (folder / "tokenizer.json").is_file():
        raise GuardVLAError(f"{folder}: no tokenizer.json (the fast tokenizer file of the checkpoint)")
    state = read_state(folder)
    cfg, arch = model_config(folder, views, chunk_size, max_text_len, state=state)
    cls = family_class("openvla-oft")
    model = cls(cfg, cls.load_tokenizer(folder, arch), read_normalizer(folder, dataset), arch=arch)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise GuardVLAError(f"{folder}: the tensors do not fit the inferred model (missing {missing[:3]}, "
                            f"unexpected {unexpected[:3]})")
    return model


def export(model, folder: str | Path, step: str = "guardvla", prefixes=PREFIXES, family: str = "openvla-oft") -> Path:
    """Write ``model`` (an openvla-oft VLA) in OFT's layout: config.json, model.safetensors, the two component
    files with DDP's ``module.`` prefix, dataset_statistics.json and tokenizer.json. Returns the folder."""
    from safetensors.torch import save_file

    if model.family != family:
        raise GuardVLAError(f"only {family} models export to this layout (this one is {model.family!r})")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    parts: dict[str, dict[str, torch.Tensor]] = {name: {} for name, _ in COMPONENTS}
    for k, v in model.state_dict().items():
        v = v.detach().contiguous().cpu()
        comp = next((name for name, dst in COMPONENTS if k.startswith(dst)), None)
        if comp is not None:
            parts[comp]["module." + k[len(comp) + 1:]] = v
            continue
        src, dst = next((s, d) for s, d in prefixes if k.startswith(d))
        tensors[src + k[len(dst):]] = v
    atomic_save(folder / "model.safetensors", lambda tmp: save_file(tensors, str(tmp)), suffix=".safetensors")
    for name, sd in parts.items():
        atomic_save(folder / f"{name}--{step}_checkpoint.pt", lambda tmp, sd=sd: torch.save(sd, tmp))
    atomic_write_json(folder / "config.json", model.arch["hf_config"])
    if model.normalizer is not None:
        n = model.normalizer
        live = [not (lo == -1.0 and h == 1.0) for lo, h in zip(n.action_low, n.action_high)]  # else: pass-through
        q01 = [m - s for m, s in zip(n.proprio_mean, n.proprio_std)]
        q99 = [m + s for m, s in zip(n.proprio_mean, n.proprio_std)]
        atomic_write_json(folder / STATS, {"guardvla": {
            "action": {"q01": list(n.action_low), "q99": list(n.action_high), "mask": live},
            "proprio": {"q01": q01, "q99": q99}}})
    model.tokenizer._tok.save(str(folder / "tokenizer.json"))
    return folder
