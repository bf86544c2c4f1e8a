"""pi05: openpi's pi0.5 (PaliGemma + a Gemma action expert, flow matching), for checkpoints in openpi's PyTorch
layout (layout.py). Submodules under GuardVLA's four parts:

    vision       <- paligemma.model.vision_tower (a SigLIP vision transformer; images in [-1, 1])
    projector    <- paligemma.model.multi_modal_projector (``linear``; its output is not rescaled)
    llm          <- paligemma.model.language_model (Gemma: RMSNorm x (1 + w), GELU-tanh gated MLP, GQA)
    action_head  <- gemma_expert.model (Gemma layers with adaptive RMSNorm) + action_in_proj, action_out_proj,
                    time_mlp_in/out

The prefix is [image tokens, (prompt tokens) x sqrt(width)] with the prompt "Task: {instruction}, State: {bins};\\n
Action: " (the normalised state in 256 bins), fully bidirectional. run_llm runs the VLM over it and keeps every
layer's rotated keys and values. The expert's suffix (action_in_proj of the noisy chunk) attends to them and to
itself (bidirectionally) layer by layer; the flow time enters only through the adaptive norms (scale, shift and
a gate on each residual). Velocity ``u = eps - a``; 10 Euler steps from t = 1 to 0 from a fixed noise draw.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.models import register_family
from guardvla.models.base import VLA, LLMOutput
from guardvla.models.openvla_oft.modeling import HEADS, PromptTokenizer, positions
from guardvla.models.tokenizer import InstructionTokenizer

PROMPT = "Task: {}, State:"
STATE_SUFFIX = ";\nAction: "
NOISE_SEED = 20_250


def rotate(x: torch.Tensor, pos: torch.Tensor, theta: float = 10000.0) -> torch.Tensor:
    """Standard (half-split) rotary embedding of (B, H, L, hd) at integer positions (B, L)."""
    hd = x.shape[-1]
    inv = theta ** (-torch.arange(0, hd, 2, device=x.device, dtype=torch.float32) / hd)
    ang = pos.float()[:, None, :, None] * inv
    cos, sin = torch.cat([ang, ang], -1).cos(), torch.cat([ang, ang], -1).sin()
    x1, x2 = x[..., : hd // 2], x[..., hd // 2 :]
    return (x.float() * cos + torch.cat([-x2, x1], -1).float() * sin).to(x.dtype)


def _heads(z: torch.Tensor, n: int, hd: int) -> torch.Tensor:
    return z.reshape(z.shape[0], z.shape[1], n, hd).transpose(1, 2)


def attend(q, k, v, allowed: torch.Tensor) -> torch.Tensor:
    """GQA attention (keys/values repeated over the query heads), scale hd^-0.5; ``allowed`` (B, Lq, Lk) bool."""
    rep = q.shape[1] // k.shape[1]
    k, v = k.repeat_interleave(rep, 1), v.repeat_interleave(rep, 1)
    logits = (q @ k.transpose(-1, -2)).float() * q.shape[-1] ** -0.5  # (autocast may run the product in bf16)
    logits = logits.masked_fill(~allowed[:, None], torch.finfo(logits.dtype).min)
    return (torch.softmax(logits, -1).to(v.dtype) @ v).to(q.dtype)


class SigLIPTower(nn.Module):
    def __init__(self, a: dict[str, Any]):
        super().__init__()
        from transformers import SiglipVisionConfig, SiglipVisionModel

        self.tower = SiglipVisionModel(SiglipVisionConfig(
            hidden_size=a["width"], num_hidden_layers=a["depth"], num_attention_heads=HEADS.get(a["width"], max(1, a["width"] // 64)),
            intermediate_size=a["mlp_hidden"], image_size=a["image_size"], patch_size=a["patch"],
            layer_norm_eps=1e-6, hidden_act="gelu_pytorch_tanh", vision_use_head=False))
        self.out_dim = a["width"]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, nv = images.shape[:2]
        h = self.tower(pixel_values=images.flatten(0, 1) * 2 - 1).last_hidden_state
        return h.reshape(b, nv * h.shape[1], -1)


class Projector(nn.Module):
    def __init__(self, din: int, dout: int):
        super().__init__()
        self.linear = nn.Linear(din, dout)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.linear(h)


class AdaRMSNorm(nn.Module):
    """RMSNorm conditioned on the flow time: ``dense(cond)`` -> scale, shift, gate; returns (n (1 + scale) + shift,
    gate)."""

    def __init__(self, d: int):
        super().__init__()
        self.dense = nn.Linear(d, 3 * d)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = x.float() * torch.rsqrt(x.float().pow(2).mean(-1, keepdim=True) + 1e-6)
        scale, shift, gate = self.dense(cond.to(self.dense.weight.dtype))[:, None].chunk(3, dim=-1)
        return (n * (1 + scale.float()) + shift.float()).to(x.dtype), gate


class _Attn(nn.Module):
    def __init__(self, d: int, heads: int, kv: int, hd: int):
        super().__init__()
        self.q_proj, self.k_proj = nn.Linear(d, heads * hd, bias=False), nn.Linear(d, kv * hd, bias=False)
        self.v_proj, self.o_proj = nn.Linear(d, kv * hd, bias=False), nn.Linear(heads * hd, d, bias=False)


class _GatedMLP(nn.Module):
    def __init__(self, d: int, hidden: int):
        super().__init__()
        self.gate_proj, self.up_proj = nn.Linear(d, hidden, bias=False), nn.Linear(d, hidden, bias=False)
        self.down_proj = nn.Linear(hidden, d, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


class ExpertLayer(nn.Module):
    def __init__(self, d: int, hidden: int, heads: int, kv: int, hd: int):
        super().__init__()
        self.self_attn, self.mlp = _Attn(d, heads, kv, hd), _GatedMLP(d, hidden)
        self.input_layernorm, self.post_attention_layernorm = AdaRMSNorm(d), AdaRMSNorm(d)


class _ExpertModel(nn.Module):
    def __init__(self, a: dict[str, Any]):
        super().__init__()
        e = a["expert"]
        self.layers = nn.ModuleList(ExpertLayer(e["width"], e["mlp_hidden"], e["heads"], e["kv_heads"], e["head_dim"])
                                    for _ in range(e["depth"]))
        self.norm = AdaRMSNorm(e["width"])


def time_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    frac = torch.linspace(0.0, 1.0, dim // 2, device=t.device, dtype=torch.float64)
    period = min_period * (max_period / min_period) ** frac
    ang = t.double()[:, None] * (2 * math.pi / period)[None]
    return torch.cat([ang.sin(), ang.cos()], -1).float()


class FlowExpertHead(nn.Module):
    """The action expert and its projections: velocity of the noisy chunk given the VLM's prefix keys/values."""

    def __init__(self, a: dict[str, Any], chunk: int, steps: int):
        super().__init__()
        e = a["expert"]
        self.model = _ExpertModel(a)
        self.action_in_proj = nn.Linear(a["action_dim"], e["width"])
        self.action_out_proj = nn.Linear(e["width"], a["action_dim"])
        self.time_mlp_in, self.time_mlp_out = nn.Linear(e["width"], e["width"]), nn.Linear(e["width"], e["width"])
        self.e, self.chunk, self.steps, self.action_dim = e, chunk, steps, a["action_dim"]
        g = torch.Generator().manual_seed(NOISE_SEED)
        self.register_buffer("noise", torch.randn(chunk, a["action_dim"], generator=g), persistent=False)

    def velocity(self, out: LLMOutput, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        e = self.e
        cond = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(time_embedding(t, e["width"]).to(x_t.dtype)))))
        x = self.action_in_proj(x_t)
        b, n = x.shape[:2]
        valid = out.attention_mask.bool()
        pos = valid.sum(1, keepdim=True) + torch.arange(n, device=x.device)[None]
        allowed = torch.cat([valid[:, None, :].expand(b, n, -1), torch.ones(b, n, n, dtype=torch.bool, device=x.device)], -1)
        for layer, (k_p, v_p) in zip(self.model.layers, out.extras["kv"]):
            h, gate = layer.input_layernorm(x, cond)
            a = layer.self_attn
            q = rotate(_heads(a.q_proj(h), e["heads"], e["head_dim"]), pos)
            k = rotate(_heads(a.k_proj(h), e["kv_heads"], e["head_dim"]), pos)
            v = _heads(a.v_proj(h), e["kv_heads"], e["head_dim"])
            o = attend(q, torch.cat([k_p.to(k.dtype), k], 2), torch.cat([v_p.to(v.dtype), v], 2), allowed)
            x = x + a.o_proj(o.transpose(1, 2).reshape(b, n, -1)) * gate
            h, gate = layer.post_attention_layernorm(x, cond)
            x = x + layer.mlp(h) * gate
        return self.action_out_proj(self.model.norm(x, cond)[0])

    def forward(self, out: LLMOutput) -> torch.Tensor:
        b = out.last.shape[0]
        x = self.noise.unsqueeze(0).expand(b, -1, -1).to(out.last.device, out.last.dtype)
        dt = 1.0 / self.steps
        for k in range(self.steps):
            t = torch.full((b,), 1.0 - k * dt, device=x.device)
            x = x - dt * self.velocity(out, x, t).to(x.dtype)
        return x[..., : K.ACTION_DIM]

    def loss(self, out: LLMOutput, actions: torch.Tensor) -> torch.Tensor:
        a = F.pad(actions.float(), (0, self.action_dim - actions.shape[-1]))
        b = a.shape[0]
        t = torch.distributions.Beta(1.5, 1.0).sample((b,)).to(a.device) * 0.999 + 0.001
        eps = torch.randn_like(a)
        x_t = t[:, None, None] * eps + (1 - t[:, None, None]) * a
        return F.mse_loss(self.velocity(out, x_t, t).float(), eps - a)


@register_family("pi05")
class Pi05(VLA):
    """Built from ``arch`` (layout.py infers it from an openpi checkpoint); not trained from scratch here."""

    @classmethod
    def load_tokenizer(cls, folder: Path, arch: dict[str, Any] | None) -> InstructionTokenizer:
        from tokenizers import Tokenizer

        return PromptTokenizer(Tokenizer.from_file(str(Path(folder) / "tokenizer.json")), arch.get("pad_token_id", 0),
                               arch.get("prompt", PROMPT))

    def build_modules(self) -> None:
        if not self.arch:
            raise GuardVLAError("pi05 models come from openpi checkpoints (guardvla.models.pi05.layout.load)")
        a = self.arch
        self.vision = SigLIPTower(a["vision"])
        self.projector = Projector(self.vision.out_dim, self.cfg.hidden_size)
        self.llm = self.build_llm()
        self.action_head = self.build_action_head()
        self.llm.embed_tokens.requires_grad_(False)
        # the expert reads the VLM's keys and values only: the last layer's query, output and MLP weights and the
        # final norm shape nothing the actions see (trigger mode's H_c reads them), so training leaves them as is
        last = self.llm.layers[-1]
        for m in (last.self_attn.q_proj, last.self_attn.o_proj, last.mlp, last.post_attention_layernorm, self.llm.norm):
            m.requires_grad_(False)

    def build_llm(self) -> nn.Module:
        from transformers import GemmaConfig, GemmaModel

        v = self.arch["vlm"]
        return GemmaModel(GemmaConfig(vocab_size=v["vocab_size"], hidden_size=v["width"], num_hidden_layers=v["depth"],
                                      num_attention_heads=v["heads"], num_key_value_heads=v["kv_heads"],
                                      head_dim=v["head_dim"], intermediate_size=v["mlp_hidden"],
                                      hidden_activation="gelu_pytorch_tanh", max_position_embeddings=2048))

    def build_action_head(self) -> nn.Module:
        return FlowExpertHead(self.arch, self.cfg.chunk_size, self.cfg.flow_steps)

    def task_loss(self, out: LLMOutput, actions: torch.Tensor) -> torch.Tensor:
        if not isinstance(self.action_head, FlowExpertHead):
            return super().task_loss(out, actions)
        return self.action_head.loss(out, actions)

    def _state_tokens(self, proprio: torch.Tensor) -> list[list[int]]:
        """' s_1 s_2 ...;\\nAction: ' per sample: the normalised state in 256 bins (pi0.5's discrete state)."""
        bins = torch.bucketize(proprio.float().clamp(-1, 1), torch.linspace(-1, 1, 257, device=proprio.device)[:-1],
                               right=True) - 1
        return [self._state_ids(tuple(row)) for row in bins.tolist()]

    def _state_ids(self, row: tuple[int, ...]) -> list[int]:
        """The prompt ids of one binned state (cached per model: rollouts and training revisit the same bins)."""
        cache = self.__dict__.setdefault("_state_id_cache", {})
        if row not in cache:
            if len(cache) >= 65536:
                cache.clear()
            cache[row] = self.tokenizer._tok.encode(" ".join(str(int(x)) for x in row) + STATE_SUFFIX,
                                                    add_special_tokens=False).ids
        return cache[row]

    def run_llm(self, visual_tokens: torch.Tensor, batch: dict[str, torch.Tensor]) -> LLMOutput:
        v = self.arch["vlm"]
        emb = self.llm.embed_tokens
        ids, mask = batch["text_ids"], batch["text_mask"]
        state = self._state_tokens(batch[K.PROPRIO])
        width = max(len(s) for s in state)
        st_ids = torch.full((ids.shape[0], width), self.tokenizer.pad_id, dtype=torch.long, device=ids.device)
        st_mask = torch.zeros_like(st_ids)
        for i, s in enumerate(state):
            st_ids[i, : len(s)] = torch.tensor(s, device=ids.device)
            st_mask[i, : len(s)] = 1
        text = emb(torch.cat([ids, st_ids], 1)) * math.sqrt(v["width"])
        x = torch.cat([visual_tokens.to(text.dtype), text], 1)
        b, n_vis = x.shape[0], visual_tokens.shape[1]
        valid = torch.cat([torch.ones(b, n_vis, dtype=torch.long, device=x.device), mask, st_mask], 1)
        segments = {"visual": slice(0, n_vis), "text": slice(n_vis, x.shape[1]), "query": slice(n_vis, x.shape[1])}
        pos = positions(valid)
        allowed = valid.bool()[:, None, :] & valid.bool()[:, :, None]
        hidden, kv = [x], []
        for layer in self.llm.layers:
            a = layer.self_attn
            h = layer.input_layernorm(x)
            q = rotate(_heads(a.q_proj(h), v["heads"], v["head_dim"]), pos)
            k = rotate(_heads(a.k_proj(h), v["kv_heads"], v["head_dim"]), pos)
            val = _heads(a.v_proj(h), v["kv_heads"], v["head_dim"])
            kv.append((k, val))
            o = attend(q, k, val, allowed)
            x = x + a.o_proj(o.transpose(1, 2).reshape(b, x.shape[1], -1))
            x = x + layer.mlp(layer.post_attention_layernorm(x))
            hidden.append(x)
        hidden[-1] = self.llm.norm(x)
        return LLMOutput(tuple(hidden), segments, valid, extras={"kv": kv})
