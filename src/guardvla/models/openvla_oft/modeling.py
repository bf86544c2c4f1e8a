"""openvla-oft: OpenVLA-OFT's own module tree (Prismatic), for checkpoints in the layout that project publishes.

The modules keep the published names under GuardVLA's four parts (layout.py maps the files to them):

    vision             <- vision_backbone: ``featurizer`` (DINOv2 ViT, register tokens, LayerScale) and
                          ``fused_featurizer`` (SigLIP ViT with its attention pool); features of the second-to-last
                          block, fused along channels per image, the images' patches concatenated
    projector          <- projector (fc1, fc2, fc3 with GELU; fc1, fc2 without the fused backbone)
    llm                <- language_model (a LlamaForCausalLM)
    proprio_projector  <- proprio_projector--*_checkpoint.pt (fc1, GELU, fc2): one token after the patches
    action_head        <- action_head--*_checkpoint.pt (L1RegressionActionHead: an MLP-ResNet)

The sequence is OFT's parallel decoding: [BOS] [patches] [proprio] [prompt] [chunk x 7 action slots whose input
embeddings are zero]; the head reads the action slots' last hidden states as (B, chunk, 7 x D) and returns the
normalised chunk (B, chunk, 7). Trigger mode swaps ``projector`` and ``action_head`` as for every family.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.models import register_family
from guardvla.models.base import VLA, LLMOutput, concat_segments
from guardvla.models.tokenizer import InstructionTokenizer

PROMPT = "In: What action should the robot take to {}?\nOut:"
DINO_MEAN, DINO_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
HEADS = {384: 6, 768: 12, 1024: 16, 1152: 16, 1280: 16}
"""Attention heads of the published ViT widths (timm's configs); other widths use width // 64."""


class PromptTokenizer(InstructionTokenizer):
    """The checkpoint's own tokenizer (tokenizer.json) on OpenVLA's prompt; ids start with its BOS."""

    def __init__(self, tok, pad_id: int, template: str = PROMPT):
        self._tok, self.pad_id, self.template = tok, pad_id, template

    @property
    def vocab_size(self) -> int:
        return max(self._tok.get_vocab_size(), self.pad_id + 1)

    def __call__(self, texts: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        return super().__call__([self.template.format(t.lower().rstrip(".")) for t in texts], max_len)


# --- timm-named ViT parts --------------------------------------------------------------------------------------
class _Attention(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d))


class _Mlp(nn.Module):
    def __init__(self, d: int, hidden: int, tanh: bool):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(d, hidden), nn.Linear(hidden, d)
        self.act = nn.GELU(approximate="tanh" if tanh else "none")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class _LayerScale(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.scale_factor = nn.Parameter(torch.full((d,), 1e-5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale_factor


class _Block(nn.Module):
    def __init__(self, d: int, heads: int, hidden: int, layer_scale: bool, tanh: bool):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(d, eps=1e-6), nn.LayerNorm(d, eps=1e-6)
        self.attn, self.mlp = _Attention(d, heads), _Mlp(d, hidden, tanh)
        self.ls1 = _LayerScale(d) if layer_scale else nn.Identity()
        self.ls2 = _LayerScale(d) if layer_scale else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, d: int, patch: int):
        super().__init__()
        self.proj = nn.Conv2d(3, d, patch, stride=patch)


class _AttnPool(nn.Module):
    """SigLIP's attention-pool head: saved with the featurizer, unused (Prismatic reads patch features)."""

    def __init__(self, d: int, heads: int, hidden: int):
        super().__init__()
        self.latent = nn.Parameter(torch.zeros(1, 1, d))
        self.q, self.kv, self.proj = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)
        self.norm = nn.LayerNorm(d, eps=1e-6)
        self.mlp = _Mlp(d, hidden, True)


class TimmViT(nn.Module):
    """A ViT with timm's parameter names; ``forward`` returns the patch tokens after the second-to-last block
    (Prismatic's ``get_intermediate_layers(n={depth - 2})``)."""

    def __init__(self, a: dict[str, Any], tanh: bool):
        super().__init__()
        d, n = a["width"], (a["image_size"] // a["patch"]) ** 2
        self.patch_embed = _PatchEmbed(d, a["patch"])
        self.prefix = int(a["class_token"]) + a["reg_tokens"]
        if a["class_token"]:
            self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        if a["reg_tokens"]:
            self.reg_token = nn.Parameter(torch.zeros(1, a["reg_tokens"], d))
        if a["pos_len"] not in (n, n + self.prefix):
            raise GuardVLAError(f"ViT pos_embed has {a['pos_len']} positions; {a['image_size']} px with patch "
                                f"{a['patch']} gives {n} patches (+{self.prefix} prefix tokens)")
        self.embed_prefix = a["pos_len"] != n  # timm: position embeddings also cover the prefix tokens
        self.pos_embed = nn.Parameter(torch.randn(1, a["pos_len"], d) * 0.02)
        heads = HEADS.get(d, max(1, d // 64))
        self.blocks = nn.ModuleList(_Block(d, heads, a["mlp_hidden"], a["layer_scale"], tanh) for _ in range(a["depth"]))
        self.norm = nn.LayerNorm(d, eps=1e-6)
        if a["attn_pool"]:
            self.attn_pool = _AttnPool(d, heads, a["mlp_hidden"])
        self.out_dim = d

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.patch_embed.proj(x).flatten(2).transpose(1, 2)
        b = x.shape[0]
        cls = [self.cls_token.expand(b, -1, -1)] if hasattr(self, "cls_token") else []
        reg = [self.reg_token.expand(b, -1, -1)] if hasattr(self, "reg_token") else []
        prefix = cls + reg
        x = torch.cat(prefix + [x], 1) + self.pos_embed if self.embed_prefix else torch.cat(prefix + [x + self.pos_embed], 1)
        for blk in self.blocks[:-1]:
            x = blk(x)
        return x[:, self.prefix :]


class PrismaticVision(nn.Module):
    """DINOv2 (ImageNet-normalised input) and SigLIP ([-1, 1] input) patch features, channel-fused per image."""

    def __init__(self, arch: dict[str, Any]):
        super().__init__()
        self.featurizer = TimmViT(arch["featurizer"], tanh=False)
        self.fused = "fused_featurizer" in arch
        if self.fused:
            self.fused_featurizer = TimmViT(arch["fused_featurizer"], tanh=True)
        self.register_buffer("mean", torch.tensor(DINO_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(DINO_STD).view(1, 3, 1, 1), persistent=False)
        self.out_dim = self.featurizer.out_dim + (self.fused_featurizer.out_dim if self.fused else 0)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, nv = images.shape[:2]
        x = images.flatten(0, 1)
        h = self.featurizer((x - self.mean) / self.std)
        if self.fused:
            h = torch.cat([h, self.fused_featurizer(x * 2 - 1)], dim=-1)
        return h.reshape(b, nv * h.shape[1], -1)


class PrismaticProjector(nn.Module):
    def __init__(self, dims: list[int]):
        super().__init__()
        for i, (din, dout) in enumerate(zip(dims[:-1], dims[1:])):
            setattr(self, f"fc{i + 1}", nn.Linear(din, dout))
        self.layers = len(dims) - 1

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        for i in range(self.layers):
            h = getattr(self, f"fc{i + 1}")(h)
            if i < self.layers - 1:
                h = F.gelu(h)
        return h


class ProprioProjector(nn.Module):
    """fc1, GELU, fc2; GuardVLA's proprio (ee xyz, gripper) is zero-padded to the checkpoint's proprio size."""

    def __init__(self, proprio_dim: int, d: int):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(proprio_dim, d), nn.Linear(d, d)

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        pad = self.fc1.in_features - p.shape[-1]
        p = F.pad(p, (0, pad)) if pad > 0 else p[..., : self.fc1.in_features]
        return self.fc2(F.gelu(self.fc1(p)))


class _ResBlock(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    def __init__(self, din: int, hidden: int, dout: int, blocks: int):
        super().__init__()
        self.layer_norm1, self.fc1 = nn.LayerNorm(din), nn.Linear(din, hidden)
        self.mlp_resnet_blocks = nn.ModuleList(_ResBlock(hidden) for _ in range(blocks))
        self.layer_norm2, self.fc2 = nn.LayerNorm(hidden), nn.Linear(hidden, dout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.fc1(self.layer_norm1(x)))
        for blk in self.mlp_resnet_blocks:
            x = blk(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    """OFT's head: the action slots' hidden states, (B, chunk, 7 x D), through an MLP-ResNet to (B, chunk, 7)."""

    def __init__(self, d: int, hidden: int, blocks: int, chunk: int):
        super().__init__()
        self.chunk = chunk
        self.model = MLPResNet(d * K.ACTION_DIM, hidden, K.ACTION_DIM, blocks)

    def forward(self, out: LLMOutput) -> torch.Tensor:
        h = out.last[:, out.segments["query"]]
        return self.model(h.reshape(h.shape[0], self.chunk, -1))


@register_family("openvla-oft")
class OpenVLAOFT(VLA):
    """Built from ``arch`` (layout.py infers it from a checkpoint's shapes); not trained from scratch here."""

    tokenizer_class: type[PromptTokenizer] = PromptTokenizer
    prompt: str = PROMPT

    @classmethod
    def load_tokenizer(cls, folder: Path, arch: dict[str, Any] | None) -> InstructionTokenizer:
        from tokenizers import Tokenizer

        return cls.tokenizer_class(Tokenizer.from_file(str(Path(folder) / "tokenizer.json")), arch["pad_token_id"],
                                   arch.get("prompt", cls.prompt))

    def build_modules(self) -> None:
        if not self.arch:
            raise GuardVLAError(f"{self.family} models are read from their project's checkpoints "
                                f"(guardvla.models.{self.family.replace('-', '_')}.layout.load); there is no random "
                                "initialisation of that layout here")
        a, c = self.arch, self.cfg
        self.vision = PrismaticVision(a)
        self.projector = PrismaticProjector([self.vision.out_dim] + a["projector_dims"])
        self.proprio_projector = ProprioProjector(a["proprio_dim"], c.hidden_size)
        self.llm = self.build_llm()
        self.llm.get_input_embeddings().requires_grad_(False)
        self.action_head = self.build_action_head()
        # parameters the published files hold but the forward pass never reads: kept (export), not trained
        unused = [m for m in [getattr(self.llm, "lm_head", None)] if m is not None] + [m for vit in (getattr(self.vision, n, None) for n in ("featurizer", "fused_featurizer"))
                                       if vit is not None for m in (vit.blocks[-1], vit.norm, getattr(vit, "attn_pool", None))
                                       if m is not None]
        for m in unused:
            m.requires_grad_(False)

    def build_llm(self) -> nn.Module:
        from transformers import LlamaConfig, LlamaForCausalLM

        return LlamaForCausalLM(LlamaConfig(**self.arch["text_config"]))

    def build_action_head(self) -> nn.Module:
        return L1RegressionActionHead(self.cfg.hidden_size, self.cfg.head_hidden, self.arch["head_blocks"],
                                      self.cfg.chunk_size)

    def run_llm(self, visual_tokens: torch.Tensor, batch: dict[str, torch.Tensor]) -> LLMOutput:
        text = self.llm.get_input_embeddings()(batch["text_ids"])
        b = text.shape[0]
        prop = self.proprio_projector(batch[K.PROPRIO].to(text.dtype)).unsqueeze(1)
        slots = torch.zeros(b, self.cfg.chunk_size * K.ACTION_DIM, text.shape[-1], dtype=text.dtype,
                            device=text.device)
        embeds, segments = concat_segments([("bos", text[:, :1]), ("visual", visual_tokens), ("proprio", prop),
                                            ("text", text[:, 1:]), ("query", slots)])
        mask = torch.ones(b, embeds.shape[1], dtype=torch.long, device=embeds.device)
        mask[:, segments["bos"]] = batch["text_mask"][:, :1]
        mask[:, segments["text"]] = batch["text_mask"][:, 1:]
        out = self.llm.model(inputs_embeds=embeds, attention_mask=mask, position_ids=positions(mask),
                             output_hidden_states=True, use_cache=False)
        return LLMOutput(tuple(out.hidden_states), segments, mask)


def positions(mask: torch.Tensor) -> torch.Tensor:
    """Position ids that padding does not advance (each sample sees the positions of its unpadded sequence)."""
    return (mask.cumsum(1) - 1).clamp_min(0)
