"""oft-compact: OpenVLA-OFT in miniature.

V: small CNN or fused DINOv2 + SigLIP patch features; P: 2-layer GELU MLP; L: a Llama decoder (random init
from a LlamaConfig); proprio projector; H_a: an MLP on the last-layer hidden states of the chunk_size
action-query tokens, decoding the whole 8 x 7 chunk in parallel, trained with L1 (OFT's parallel decoding).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from guardvla import constants as K
from guardvla.models import register_family
from guardvla.models.base import VLA, LLMOutput, decoder_config_kwargs
from guardvla.models.vision import mlp


class L1ActionHead(nn.Module):
    """Per action-query token: LayerNorm + MLP -> one 7-D action; tokens are the chunk's time steps."""

    def __init__(self, hidden: int, head_hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden)
        self.mlp = mlp(hidden, head_hidden, K.ACTION_DIM, layers=3)

    def forward(self, out: LLMOutput) -> torch.Tensor:
        q = out.last[:, out.segments["query"]]
        return self.mlp(self.norm(q))


@register_family("oft-compact")
class OFTCompact(VLA):
    def build_llm(self) -> nn.Module:
        from transformers import LlamaConfig, LlamaModel

        return LlamaModel(LlamaConfig(**decoder_config_kwargs(self.cfg)))

    def build_action_head(self) -> nn.Module:
        return L1ActionHead(self.cfg.hidden_size, self.cfg.head_hidden)
