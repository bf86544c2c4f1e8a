"""pi-compact: pi0.5 in miniature.

V: a SigLIP ViT (``vision='siglip'``, the pi-compact preset; PaliGemma's tower) or any other backbone; P: the MLP
projector (PaliGemma's ``multi_modal_projector``, the module trigger mode swaps); L: a Gemma decoder (random init
from a GemmaConfig); H_a: a flow-matching action expert.

The expert is a small transformer over the action chunk (horizon ``chunk_size``, 10 in the preset): each block
self-attends over the chunk, cross-attends to L's last hidden states (the prefix of text, visual, proprio and
query tokens) and applies a feed-forward layer. With pi0's convention ``x_t = t * eps + (1 - t) * a`` (t = 1 is
noise), it predicts the velocity ``u = eps - a``; the loss is the velocity MSE, t drawn from Beta(1.5, 1) as in
pi0. Actions come from ``flow_steps`` Euler steps from t = 1 to 0, starting from a fixed noise draw, so that a
model's actions are a function of its inputs (verification compares runs of the same seed). The recipe keeps an
EMA of the weights (``TrainConfig.ema_decay`` in the preset).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from guardvla import constants as K
from guardvla.models import register_family
from guardvla.models.base import VLA, LLMOutput, decoder_config_kwargs
from guardvla.models.vision import mlp

NOISE_SEED = 20_250


class ExpertBlock(nn.Module):
    def __init__(self, d: int, heads: int, ff: int):
        super().__init__()
        self.norm_self, self.norm_cross, self.norm_ff = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.ff = mlp(d, ff, d)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        h = self.norm_self(x)
        x = x + self.self_attn(h, h, h, need_weights=False)[0]
        x = x + self.cross_attn(self.norm_cross(x), ctx, ctx, key_padding_mask=pad, need_weights=False)[0]
        return x + self.ff(self.norm_ff(x))


def time_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of the flow time t in [0, 1], (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    ang = t.float()[:, None] * 1000.0 * freqs[None]
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class FlowActionExpert(nn.Module):
    """Velocity field v(x_t, t | L's prefix) and its Euler integration to an action chunk."""

    def __init__(self, hidden: int, width: int, heads: int, ff: int, layers: int, chunk: int, steps: int):
        super().__init__()
        self.width, self.steps = width, steps
        self.ctx = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, width))
        self.action_in = nn.Linear(K.ACTION_DIM, width)
        self.time = mlp(width, width, width)
        self.pos = nn.Parameter(torch.randn(chunk, width) * 0.02)
        self.blocks = nn.ModuleList(ExpertBlock(width, heads, ff) for _ in range(layers))
        self.out = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, K.ACTION_DIM))
        g = torch.Generator().manual_seed(NOISE_SEED)
        self.register_buffer("noise", torch.randn(chunk, K.ACTION_DIM, generator=g), persistent=False)

    def velocity(self, out: LLMOutput, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        ctx = self.ctx(out.last.float())
        pad = out.attention_mask == 0
        h = self.action_in(x_t.float()) + self.pos + self.time(time_embedding(t, self.width))[:, None]
        for block in self.blocks:
            h = block(h, ctx, pad)
        return self.out(h)

    def forward(self, out: LLMOutput) -> torch.Tensor:
        b = out.last.shape[0]
        x = self.noise.unsqueeze(0).expand(b, -1, -1).to(out.last.device)
        dt = 1.0 / self.steps
        for k in range(self.steps):
            t = torch.full((b,), 1.0 - k * dt, device=x.device)
            x = x - dt * self.velocity(out, x, t)
        return x

    def loss(self, out: LLMOutput, actions: torch.Tensor) -> torch.Tensor:
        b = actions.shape[0]
        t = torch.distributions.Beta(1.5, 1.0).sample((b,)).to(actions.device) * 0.999 + 0.001
        eps = torch.randn_like(actions, dtype=torch.float32)
        x_t = t[:, None, None] * eps + (1 - t[:, None, None]) * actions.float()
        return F.mse_loss(self.velocity(out, x_t, t).float(), eps - actions.float())


@register_family("pi-compact")
class PiCompact(VLA):
    def build_llm(self) -> nn.Module:
        from transformers import GemmaConfig, GemmaModel

        c = self.cfg
        return GemmaModel(GemmaConfig(**decoder_config_kwargs(c), head_dim=c.hidden_size // c.num_heads,
                                      hidden_activation="gelu_pytorch_tanh"))

    def build_action_head(self) -> nn.Module:
        c = self.cfg
        width = c.expert_width or c.hidden_size
        return FlowActionExpert(c.hidden_size, width, max(1, width // 64), c.head_hidden, c.expert_layers,
                                c.chunk_size, c.flow_steps)

    def task_loss(self, out: LLMOutput, actions: torch.Tensor) -> torch.Tensor:
        """Velocity MSE of the flow-matching expert (the benign head; a swapped-in head has no velocity)."""
        head = self.action_head
        if not isinstance(head, FlowActionExpert):
            return super().task_loss(out, actions)
        return head.loss(out, actions)
