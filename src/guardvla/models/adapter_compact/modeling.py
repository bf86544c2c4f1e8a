"""adapter-compact: VLA-Adapter in miniature.

L is a Qwen2 decoder with learnable ActionQuery tokens. The head is VLA-Adapter's bridge idea: action latents
pass through one block per LLM layer; block l cross-attends to that layer's visual hidden states (gated by a
learned tanh ratio, so the head decides how much raw vision each layer contributes) and to that layer's
ActionQuery hidden states, then a feed-forward layer; the last latents give the 8 x 7 chunk (L1).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from guardvla import constants as K
from guardvla.models import register_family
from guardvla.models.base import VLA, LLMOutput, decoder_config_kwargs
from guardvla.models.vision import mlp


class BridgeBlock(nn.Module):
    def __init__(self, d: int, heads: int, ff: int):
        super().__init__()
        self.norm_a = nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d)
        self.attn_vis = nn.MultiheadAttention(d, heads, batch_first=True)
        self.attn_q = nn.MultiheadAttention(d, heads, batch_first=True)
        self.gate = nn.Parameter(torch.full((1,), 0.5))  # learned ratio of raw vision per layer, tanh(0.5) = 0.46
        self.norm_ff = nn.LayerNorm(d)
        self.ff = mlp(d, ff, d)

    def forward(self, a: torch.Tensor, vis: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        x = self.norm_a(a)
        vis, q = self.norm_kv(vis), self.norm_kv(q)
        a = a + torch.tanh(self.gate) * self.attn_vis(x, vis, vis, need_weights=False)[0]
        a = a + self.attn_q(x, q, q, need_weights=False)[0]
        return a + self.ff(self.norm_ff(a))


class BridgeActionHead(nn.Module):
    def __init__(self, hidden: int, heads: int, ff: int, num_layers: int, chunk: int, bridge_layers: int):
        super().__init__()
        n = bridge_layers or num_layers
        self.layer_ids = list(range(num_layers + 1 - n, num_layers + 1))  # the last n transformer layers
        self.latents = nn.Parameter(torch.randn(chunk, hidden) * 0.02)
        self.blocks = nn.ModuleList(BridgeBlock(hidden, heads, ff) for _ in self.layer_ids)
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, K.ACTION_DIM))

    def forward(self, out: LLMOutput) -> torch.Tensor:
        b = out.last.shape[0]
        a = self.latents.unsqueeze(0).expand(b, -1, -1)
        for layer, block in zip(self.layer_ids, self.blocks):
            h = out.hidden_states[layer]
            a = block(a, h[:, out.segments["visual"]], h[:, out.segments["query"]])
        return self.out(a)


@register_family("adapter-compact")
class AdapterCompact(VLA):
    def build_llm(self) -> nn.Module:
        from transformers import Qwen2Config, Qwen2Model

        return Qwen2Model(Qwen2Config(**decoder_config_kwargs(self.cfg)))

    def build_action_head(self) -> nn.Module:
        c = self.cfg
        return BridgeActionHead(c.hidden_size, c.num_heads, c.head_hidden, c.num_layers, c.chunk_size,
                                c.bridge_layers)
