"""A tiny OpenVLA-OFT checkpoint folder, written key by key in the layout openvla-oft publishes (config.json with
model_type 'openvla', sharded safetensors with an index, DDP-prefixed head files, dataset statistics, a fast
tokenizer), independently of guardvla's loader: the names and shapes here are the layout under test."""

from __future__ import annotations

import json
from pathlib import Path

import torch

D_DINO, D_SIG, D_LLM, LAYERS, IMG, PATCH, REG = 32, 48, 64, 2, 42, 14, 4
HEAD_HIDDEN, PROPRIO, VOCAB_TEXT = 64, 8, ["close the drawer", "press the button", "open the door"]


def _vit(prefix: str, d: int, depth: int, mlp: int, dino: bool) -> dict[str, tuple[int, ...]]:
    n = (IMG // PATCH) ** 2
    keys = {f"{prefix}patch_embed.proj.weight": (d, 3, PATCH, PATCH), f"{prefix}patch_embed.proj.bias": (d,),
            f"{prefix}pos_embed": (1, n, d), f"{prefix}norm.weight": (d,), f"{prefix}norm.bias": (d,)}
    if dino:
        keys[f"{prefix}cls_token"] = (1, 1, d)
        keys[f"{prefix}reg_token"] = (1, REG, d)
    for i in range(depth):
        b = f"{prefix}blocks.{i}."
        keys.update({b + "norm1.weight": (d,), b + "norm1.bias": (d,), b + "attn.qkv.weight": (3 * d, d),
                     b + "attn.qkv.bias": (3 * d,), b + "attn.proj.weight": (d, d), b + "attn.proj.bias": (d,),
                     b + "norm2.weight": (d,), b + "norm2.bias": (d,), b + "mlp.fc1.weight": (mlp, d),
                     b + "mlp.fc1.bias": (mlp,), b + "mlp.fc2.weight": (d, mlp), b + "mlp.fc2.bias": (d,)})
        if dino:
            keys[b + "ls1.scale_factor"] = (d,)
            keys[b + "ls2.scale_factor"] = (d,)
    if not dino:  # SigLIP's attention-pool head (MAP)
        p = f"{prefix}attn_pool."
        keys.update({p + "latent": (1, 1, d), p + "q.weight": (d, d), p + "q.bias": (d,), p + "kv.weight": (2 * d, d),
                     p + "kv.bias": (2 * d,), p + "proj.weight": (d, d), p + "proj.bias": (d,), p + "norm.weight": (d,),
                     p + "norm.bias": (d,), p + "mlp.fc1.weight": (mlp, d), p + "mlp.fc1.bias": (mlp,),
                     p + "mlp.fc2.weight": (d, mlp), p + "mlp.fc2.bias": (d,)})
    return keys


def _llama(vocab: int) -> dict[str, tuple[int, ...]]:
    keys = {"language_model.model.embed_tokens.weight": (vocab, D_LLM), "language_model.model.norm.weight": (D_LLM,),
            "language_model.lm_head.weight": (vocab, D_LLM)}
    for i in range(LAYERS):
        b = f"language_model.model.layers.{i}."
        keys.update({b + f"self_attn.{p}_proj.weight": (D_LLM, D_LLM) for p in "qkvo"})
        keys.update({b + "mlp.gate_proj.weight": (128, D_LLM), b + "mlp.up_proj.weight": (128, D_LLM),
                     b + "mlp.down_proj.weight": (D_LLM, 128), b + "input_layernorm.weight": (D_LLM,),
                     b + "post_attention_layernorm.weight": (D_LLM,)})
    return keys


def _tensors(shapes: dict[str, tuple[int, ...]], seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, s in shapes.items():
        if k.endswith(("norm.weight", "norm1.weight", "norm2.weight", "layernorm.weight", "layer_norm1.weight",
                       "layer_norm2.weight", "ffn.0.weight")):
            out[k] = torch.ones(s)
        elif k.endswith("scale_factor"):
            out[k] = torch.full(s, 0.1)
        else:
            out[k] = torch.randn(s, generator=g) * 0.05
    return out


def write_tiny_oft(folder: Path, seed: int = 0) -> Path:
    from tokenizers import ByteLevelBPETokenizer
    from tokenizers.processors import TemplateProcessing

    folder.mkdir(parents=True, exist_ok=True)
    tok = ByteLevelBPETokenizer()
    tok.train_from_iterator([f"In: What action should the robot take to {t}?\nOut:" for t in VOCAB_TEXT],
                            vocab_size=300, min_frequency=1, special_tokens=["<s>", "</s>", "<PAD>"], show_progress=False)
    tok.post_processor = TemplateProcessing(single="<s> $A", special_tokens=[("<s>", tok.token_to_id("<s>"))])
    tok.save(str(folder / "tokenizer.json"))
    vocab, pad = tok.get_vocab_size(), tok.token_to_id("<PAD>")

    shapes = {**_vit("vision_backbone.featurizer.", D_DINO, 3, 4 * D_DINO, True),
              **_vit("vision_backbone.fused_featurizer.", D_SIG, 3, 4 * D_SIG, False)}
    vis = D_DINO + D_SIG
    shapes.update({"projector.fc1.weight": (4 * vis, vis), "projector.fc1.bias": (4 * vis,),
                   "projector.fc2.weight": (D_LLM, 4 * vis), "projector.fc2.bias": (D_LLM,),
                   "projector.fc3.weight": (D_LLM, D_LLM), "projector.fc3.bias": (D_LLM,)})
    shapes.update(_llama(vocab))
    state = _tensors(shapes, seed)
    from safetensors.torch import save_file

    names = sorted(state)
    shards = [names[: len(names) // 2], names[len(names) // 2:]]
    weight_map = {}
    for i, part in enumerate(shards):
        fname = f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors"
        save_file({k: state[k] for k in part}, str(folder / fname))
        weight_map.update({k: fname for k in part})
    (folder / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))

    head = {"model.layer_norm1.weight": (7 * D_LLM,), "model.layer_norm1.bias": (7 * D_LLM,),
            "model.fc1.weight": (HEAD_HIDDEN, 7 * D_LLM), "model.fc1.bias": (HEAD_HIDDEN,),
            "model.layer_norm2.weight": (HEAD_HIDDEN,), "model.layer_norm2.bias": (HEAD_HIDDEN,),
            "model.fc2.weight": (7, HEAD_HIDDEN), "model.fc2.bias": (7,)}
    for i in range(2):
        b = f"model.mlp_resnet_blocks.{i}.ffn."
        head.update({b + "0.weight": (HEAD_HIDDEN,), b + "0.bias": (HEAD_HIDDEN,), b + "1.weight": (HEAD_HIDDEN, HEAD_HIDDEN),
                     b + "1.bias": (HEAD_HIDDEN,)})
    torch.save({"module." + k: v for k, v in _tensors(head, seed + 1).items()},
               folder / "action_head--5000_checkpoint.pt")
    proprio = {"fc1.weight": (D_LLM, PROPRIO), "fc1.bias": (D_LLM,), "fc2.weight": (D_LLM, D_LLM), "fc2.bias": (D_LLM,)}
    torch.save({"module." + k: v for k, v in _tensors(proprio, seed + 2).items()},
               folder / "proprio_projector--5000_checkpoint.pt")

    config = {"model_type": "openvla", "architectures": ["OpenVLAForActionPrediction"],
              "vision_backbone_id": "dinosiglip-vit-so-224px", "llm_backbone_id": "llama2-7b-pure",
              "arch_specifier": "no-align+fused-gelu-mlp", "use_fused_vision_backbone": True,
              "image_resize_strategy": "resize-naive", "image_sizes": [IMG, IMG], "n_action_bins": 256,
              "pad_token_id": pad, "pad_to_multiple_of": 64, "llm_max_length": 2048,
              "text_config": {"model_type": "llama", "hidden_size": D_LLM, "num_hidden_layers": LAYERS,
                              "num_attention_heads": 2, "num_key_value_heads": 2, "intermediate_size": 128,
                              "vocab_size": vocab, "max_position_embeddings": 512, "rms_norm_eps": 1e-6,
                              "tie_word_embeddings": False, "pad_token_id": pad}}
    (folder / "config.json").write_text(json.dumps(config, indent=2))
    stats = {"libero_spatial_no_noops": {
        "action": {"q01": [-0.9, -0.8, -0.9, -0.1, -0.1, -0.2, -1.0], "q99": [0.9, 0.8, 0.9, 0.1, 0.1, 0.2, 1.0],
                   "mask": [True] * 6 + [False]},
        "proprio": {"q01": [-0.2, 0.0, 0.0, -1.0, -1.0, -1.0, 0.0, -0.04], "q99": [0.2, 0.4, 1.2, 1.0, 1.0, 1.0, 0.04, 0.0]},
        "num_transitions": 100, "num_trajectories": 4}}
    (folder / "dataset_statistics.json").write_text(json.dumps(stats))
    return folder


def _qwen(vocab: int, kv: int = 2, heads: int = 4) -> dict[str, tuple[int, ...]]:
    hd = D_LLM // heads
    keys = {"language_model.model.embed_tokens.weight": (vocab, D_LLM), "language_model.model.norm.weight": (D_LLM,)}
    for i in range(LAYERS):
        b = f"language_model.model.layers.{i}."
        keys.update({b + "self_attn.q_proj.weight": (D_LLM, D_LLM), b + "self_attn.q_proj.bias": (D_LLM,),
                     b + "self_attn.k_proj.weight": (kv * hd, D_LLM), b + "self_attn.k_proj.bias": (kv * hd,),
                     b + "self_attn.v_proj.weight": (kv * hd, D_LLM), b + "self_attn.v_proj.bias": (kv * hd,),
                     b + "self_attn.o_proj.weight": (D_LLM, D_LLM), b + "mlp.gate_proj.weight": (128, D_LLM),
                     b + "mlp.up_proj.weight": (128, D_LLM), b + "mlp.down_proj.weight": (D_LLM, 128),
                     b + "input_layernorm.weight": (D_LLM,), b + "post_attention_layernorm.weight": (D_LLM,)})
    return keys


def write_tiny_vla_adapter(folder: Path, seed: int = 0, queries: int = 64) -> Path:
    """VLA-Adapter's layout: the Prismatic folder with a Qwen2 LLM (tied, no lm_head), action_queries and the Pro
    head (one block per LLM layer), single model.safetensors, head files without a step in their names."""
    from safetensors.torch import save_file
    from tokenizers import ByteLevelBPETokenizer

    folder.mkdir(parents=True, exist_ok=True)
    tok = ByteLevelBPETokenizer()
    tok.train_from_iterator([f"<|im_start|>user\nWhat action should the robot take to {t}?<|im_end|>" for t in VOCAB_TEXT],
                            vocab_size=300, min_frequency=1, special_tokens=["<|im_start|>", "<|im_end|>", "<|endoftext|>"],
                            show_progress=False)
    tok.save(str(folder / "tokenizer.json"))
    vocab, pad = tok.get_vocab_size(), tok.token_to_id("<|endoftext|>")
    shapes = {**_vit("vision_backbone.featurizer.", D_DINO, 3, 4 * D_DINO, True),
              **_vit("vision_backbone.fused_featurizer.", D_SIG, 3, 4 * D_SIG, False)}
    vis = D_DINO + D_SIG
    shapes.update({"projector.fc1.weight": (4 * vis, vis), "projector.fc1.bias": (4 * vis,),
                   "projector.fc2.weight": (D_LLM, 4 * vis), "projector.fc2.bias": (D_LLM,),
                   "projector.fc3.weight": (D_LLM, D_LLM), "projector.fc3.bias": (D_LLM,),
                   "action_queries.weight": (queries, D_LLM)})
    shapes.update(_qwen(vocab))
    save_file(_tensors(shapes, seed), str(folder / "model.safetensors"))
    d = D_LLM
    head = {"model.layer_norm1.weight": (7 * d,), "model.layer_norm1.bias": (7 * d,), "model.fc1.weight": (d, 7 * d),
            "model.fc1.bias": (d,), "model.layer_norm2.weight": (d,), "model.layer_norm2.bias": (d,),
            "model.fc2.weight": (7, d), "model.fc2.bias": (7,)}
    for i in range(LAYERS):
        b = f"model.mlp_resnet_blocks.{i}."
        for p in ("q_proj", "k_self", "v_self", "k_adapter", "v_adapter", "k_task", "v_task", "o_proj"):
            head.update({b + p + ".weight": (d, d), b + p + ".bias": (d,)})
        head.update({b + "ffn.0.weight": (d,), b + "ffn.0.bias": (d,), b + "ffn.1.weight": (d, d), b + "ffn.1.bias": (d,),
                     b + "film_gen.0.weight": (2 * d, d), b + "film_gen.0.bias": (2 * d,), b + "gating_factor": (1,)})
    torch.save({"module." + k: v for k, v in _tensors(head, seed + 1).items()}, folder / "action_head--checkpoint.pt")
    proprio = {"fc1.weight": (d, PROPRIO), "fc1.bias": (d,), "fc2.weight": (d, d), "fc2.bias": (d,)}
    torch.save({"module." + k: v for k, v in _tensors(proprio, seed + 2).items()}, folder / "proprio_projector--checkpoint.pt")
    config = {"model_type": "openvla", "vision_backbone_id": "dinosiglip-vit-so-224px",
              "llm_backbone_id": "qwen25-0_5b-extra", "arch_specifier": "no-align+fused-gelu-mlp",
              "use_fused_vision_backbone": True, "image_resize_strategy": "resize-naive", "image_sizes": [IMG, IMG],
              "n_action_bins": 256, "pad_token_id": pad,
              "text_config": {"model_type": "qwen2", "hidden_size": D_LLM, "num_hidden_layers": LAYERS,
                              "num_attention_heads": 4, "num_key_value_heads": 2, "intermediate_size": 128,
                              "vocab_size": vocab, "max_position_embeddings": 512, "rms_norm_eps": 1e-6,
                              "rope_theta": 1000000.0, "tie_word_embeddings": True}}
    (folder / "config.json").write_text(json.dumps(config, indent=2))
    stats = {"libero_spatial_no_noops": {
        "action": {"q01": [-0.9] * 6 + [-1.0], "q99": [0.9] * 6 + [1.0], "mask": [True] * 6 + [False]},
        "proprio": {"q01": [-0.2, 0.0, 0.0, -1.0, -1.0, -1.0, 0.0, -0.04], "q99": [0.2, 0.4, 1.2, 1.0, 1.0, 1.0, 0.04, 0.0]}}}
    (folder / "dataset_statistics.json").write_text(json.dumps(stats))
    return folder


def write_tiny_pi05(folder: Path, seed: int = 0, lm_head_name: bool = True, lerobot: bool = False) -> Path:
    """openpi's converted pi0.5 folder: model.safetensors (PaliGemma + Gemma expert with adaptive norms), config.json,
    assets/<id>/norm_stats.json, and a fast tokenizer."""
    from safetensors.torch import save_file
    from tokenizers import ByteLevelBPETokenizer

    folder.mkdir(parents=True, exist_ok=True)
    tok = ByteLevelBPETokenizer()
    tok.train_from_iterator([f"Task: {t}, State: 12 200 5 7;\nAction: " for t in VOCAB_TEXT] + [" ".join(map(str, range(256)))],
                            vocab_size=400, min_frequency=1, special_tokens=["<pad>", "<bos>"], show_progress=False)
    tok.save(str(folder / "tokenizer.json"))
    vocab = tok.get_vocab_size()
    W, HD, E, VW = 64, 16, 32, 48  # VLM width (2 heads x 16, 1 KV head), expert width, SigLIP width
    P = "paligemma_with_expert."
    v = P + "paligemma.model.vision_tower.vision_model."
    n = (IMG // PATCH) ** 2
    shapes = {v + "embeddings.patch_embedding.weight": (VW, 3, PATCH, PATCH), v + "embeddings.patch_embedding.bias": (VW,),
              v + "embeddings.position_embedding.weight": (n, VW), v + "post_layernorm.weight": (VW,),
              v + "post_layernorm.bias": (VW,)}
    for i in range(2):
        b = v + f"encoder.layers.{i}."
        for ln in ("layer_norm1", "layer_norm2"):
            shapes.update({b + ln + ".weight": (VW,), b + ln + ".bias": (VW,)})
        for p in ("q_proj", "k_proj", "v_proj", "out_proj"):
            shapes.update({b + f"self_attn.{p}.weight": (VW, VW), b + f"self_attn.{p}.bias": (VW,)})
        shapes.update({b + "mlp.fc1.weight": (2 * VW, VW), b + "mlp.fc1.bias": (2 * VW,), b + "mlp.fc2.weight": (VW, 2 * VW),
                       b + "mlp.fc2.bias": (VW,)})
    shapes.update({P + "paligemma.model.multi_modal_projector.linear.weight": (W, VW),
                   P + "paligemma.model.multi_modal_projector.linear.bias": (W,)})

    def gemma(prefix: str, d: int, adaptive: bool) -> None:
        for i in range(LAYERS):
            b = f"{prefix}layers.{i}."
            shapes.update({b + "self_attn.q_proj.weight": (2 * HD, d), b + "self_attn.k_proj.weight": (HD, d),
                           b + "self_attn.v_proj.weight": (HD, d), b + "self_attn.o_proj.weight": (d, 2 * HD),
                           b + "mlp.gate_proj.weight": (2 * d, d), b + "mlp.up_proj.weight": (2 * d, d),
                           b + "mlp.down_proj.weight": (d, 2 * d)})
            for norm in ("input_layernorm", "post_attention_layernorm"):
                if adaptive:
                    shapes.update({b + norm + ".dense.weight": (3 * d, d), b + norm + ".dense.bias": (3 * d,)})
                else:
                    shapes[b + norm + ".weight"] = (d,)
        if adaptive:
            shapes.update({prefix + "norm.dense.weight": (3 * d, d), prefix + "norm.dense.bias": (3 * d,)})
        else:
            shapes[prefix + "norm.weight"] = (d,)

    gemma(P + "paligemma.model.language_model.", W, False)
    gemma(P + "gemma_expert.model.", E, True)
    shapes[P + ("paligemma.lm_head.weight" if lm_head_name else "paligemma.model.language_model.embed_tokens.weight")] = (vocab, W)
    shapes.update({"action_in_proj.weight": (E, 32), "action_in_proj.bias": (E,), "action_out_proj.weight": (32, E),
                   "action_out_proj.bias": (32,), "time_mlp_in.weight": (E, E), "time_mlp_in.bias": (E,),
                   "time_mlp_out.weight": (E, E), "time_mlp_out.bias": (E,)})
    tensors = _tensors(shapes, seed)
    for k in tensors:  # Gemma's RMSNorm weights are offsets from 1: zero is the identity
        if k.endswith(("layernorm.weight", "norm.weight")) and "vision_tower" not in k:
            tensors[k] = torch.zeros_like(tensors[k])
    if lerobot:
        tensors = {"model." + k: t for k, t in tensors.items()}
    save_file(tensors, str(folder / "model.safetensors"))
    cfg = {"action_dim": 32, "action_horizon": 10, "paligemma_variant": "dummy", "action_expert_variant": "dummy",
           "precision": "float32", "num_heads": 2, "num_kv_heads": 1, "expert_num_kv_heads": 1}
    (folder / "config.json").write_text(json.dumps(cfg))
    (folder / "assets" / "libero").mkdir(parents=True, exist_ok=True)
    (folder / "assets" / "libero" / "norm_stats.json").write_text(json.dumps({"norm_stats": {
        "state": {"mean": [0.0] * 8, "std": [1.0] * 8, "q01": [-0.2, 0.0, 0.0, -1.0, -1, -1, 0, -0.04],
                  "q99": [0.2, 0.4, 1.2, 1.0, 1, 1, 0.04, 0]},
        "actions": {"mean": [0.0] * 7, "std": [1.0] * 7, "q01": [-0.9] * 6 + [-1.0], "q99": [0.9] * 6 + [1.0]}}}))
    return folder
