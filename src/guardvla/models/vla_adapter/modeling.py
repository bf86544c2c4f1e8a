"""vla-adapter: VLA-Adapter's own module tree (Prismatic with Qwen2.5-0.5B and the bridge-attention "Pro" head),
for checkpoints in the layout that project publishes (layout.py).

    vision, projector  as openvla-oft (DINOv2 + SigLIP, fc1/fc2/fc3)
    llm                <- language_model.model (a Qwen2Model; embeddings tied, no lm_head in the files)
    action_queries     <- action_queries (64 learned query embeddings)
    proprio_projector  <- proprio_projector--*checkpoint.pt: feeds the head, never the LLM
    action_head        <- action_head--*checkpoint.pt: the Pro MLP-ResNet, one block per LLM layer

L runs causally over [first prompt token] [patches] [rest of the prompt] [64 queries] [stop token]. Block i of the
head reads hidden-state layer i + 1 at two slices, as VLA-Adapter trains and evaluates: the first V positions
(the first prompt token and V - 1 patches) and the 64 positions ending one before the last query (the last
prompt token and queries 0..62). The prompt is left-padded within its segment and position ids skip padding,
so every sample sees the positions of its own unpadded sequence.
"""

from __future__ import annotations

import math
import torch
import torch.nn as nn
import torch.nn.functional as F

from guardvla import constants as K
from guardvla.models import register_family
from guardvla.models.base import LLMOutput, concat_segments
from guardvla.models.openvla_oft.modeling import OpenVLAOFT, PromptTokenizer, positions

PROMPT = ("<|im_start|>system\nYou are Qwen, created by Alibaba Cloud. You are a helpful assistant.<|im_end|>\n"
          "<|im_start|>user\nWhat action should the robot take to {}?<|im_end|>\n<|im_start|>assistant\n")
HEADS = 8


class LeftPaddedPromptTokenizer(PromptTokenizer):
    """The first token stays first; the rest of the prompt is left-padded (it must end next to the queries)."""

    def __call__(self, texts: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        ids = torch.full((len(texts), max_len), self.pad_id, dtype=torch.long)
        mask = torch.zeros((len(texts), max_len), dtype=torch.long)
        for i, t in enumerate(texts):
            enc = self._tok.encode(self.template.format(t.lower().rstrip("."))).ids
            first, rest = enc[:1], enc[1:][-(max_len - 1):]
            ids[i, 0], mask[i, 0] = first[0], 1
            if rest:
                ids[i, max_len - len(rest):] = torch.tensor(rest, dtype=torch.long)
                mask[i, max_len - len(rest):] = 1
        return ids, mask


def rope(x: torch.Tensor) -> torch.Tensor:
    """VLA-Adapter's rotary embedding of (B, H, L, hd), positions 0..L-1: cos/sin tables in the half-split layout
    (``cat([f, f])``) applied with an interleaved rotation of pairs (x_2j, x_2j+1) -> (-x_2j+1, x_2j)."""
    hd, n = x.shape[-1], x.shape[-2]
    inv = 10000.0 ** (-torch.arange(0, hd, 2, device=x.device, dtype=torch.float32) / hd)
    ang = torch.arange(n, device=x.device, dtype=torch.float32)[:, None] * inv[None]
    ang = torch.cat([ang, ang], dim=-1)
    rot = torch.stack([-x[..., 1::2], x[..., 0::2]], dim=-1).flatten(-2)
    return x * ang.cos().to(x.dtype) + rot * ang.sin().to(x.dtype)


class ProBlock(nn.Module):
    """One bridge block: queries from the action latents; keys/values from the latents themselves, from the
    layer's action-query states plus proprio ("adapter"), and from its vision states ("task", logits scaled by
    tanh(gating_factor)); one softmax over all keys; o_proj; then ReLU(Linear(LayerNorm(attn + x)))."""

    def __init__(self, d: int):
        super().__init__()
        for name in ("q_proj", "k_self", "v_self", "k_adapter", "v_adapter", "k_task", "v_task", "o_proj"):
            setattr(self, name, nn.Linear(d, d))
        self.gating_factor = nn.Parameter(torch.zeros(1))
        self.ffn = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.ReLU())
        self.film_gen = nn.Sequential(nn.Linear(d, 2 * d))  # saved by VLA-Adapter, unused by its forward pass
        self.film_gen.requires_grad_(False)

    def forward(self, x: torch.Tensor, task: torch.Tensor, adapter: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        hd = d // HEADS

        def heads(z: torch.Tensor) -> torch.Tensor:
            return z.reshape(b, z.shape[1], HEADS, hd).transpose(1, 2)

        q = rope(heads(self.q_proj(x)))
        ks, ka, kt = rope(heads(self.k_self(x))), rope(heads(self.k_adapter(adapter))), rope(heads(self.k_task(task)))
        vs, va, vt = heads(self.v_self(x)), heads(self.v_adapter(adapter)), heads(self.v_task(task))
        g = torch.tanh(self.gating_factor)
        logits = torch.cat([q @ ks.transpose(-1, -2), q @ ka.transpose(-1, -2), g * (q @ kt.transpose(-1, -2))], -1)
        attn = torch.softmax(logits.float() / math.sqrt(hd), dim=-1).to(x.dtype)
        out = (attn @ torch.cat([vs, va, vt], dim=2)).transpose(1, 2).reshape(b, t, d)
        return self.ffn(self.o_proj(out) + x)


class ProMLPResNet(nn.Module):
    def __init__(self, d: int, blocks: int):
        super().__init__()
        self.layer_norm1, self.fc1 = nn.LayerNorm(d * K.ACTION_DIM), nn.Linear(d * K.ACTION_DIM, d)
        self.mlp_resnet_blocks = nn.ModuleList(ProBlock(d) for _ in range(blocks))
        self.layer_norm2, self.fc2 = nn.LayerNorm(d), nn.Linear(d, K.ACTION_DIM)


class ProActionHead(nn.Module):
    """L1RegressionActionHead (Pro): action latents start at zero (B, chunk, 7 x D); block i reads layer i + 1."""

    def __init__(self, d: int, blocks: int, chunk: int):
        super().__init__()
        self.chunk, self.d = chunk, d
        self.model = ProMLPResNet(d, blocks)
        self.model.layer_norm1.weight.requires_grad_(False)  # LN of the zero latents is its bias: the weight is inert

    def forward(self, out: LLMOutput) -> torch.Tensor:
        m, seg = self.model, out.segments
        h0 = out.last
        b = h0.shape[0]
        n_task = seg["visual"].stop - seg["visual"].start
        q0 = seg["query"].start
        x = torch.zeros(b, self.chunk, self.d * K.ACTION_DIM, dtype=h0.dtype, device=h0.device)
        x = F.relu(m.fc1(m.layer_norm1(x)))
        proprio = out.extras["proprio"].to(h0.dtype)
        for i, blk in enumerate(m.mlp_resnet_blocks):
            h = out.hidden_states[i + 1]
            task = h[:, :n_task]
            adapter = torch.cat([h[:, q0 - 1 : q0 - 1 + (seg["query"].stop - q0)], proprio], dim=1)
            x = blk(x, task, adapter)
        return m.fc2(m.layer_norm2(x))


@register_family("vla-adapter")
class VLAAdapter(OpenVLAOFT):
    """OpenVLA-OFT's vision, projector and proprio projector with VLA-Adapter's LLM, queries, head and sequence."""

    tokenizer_class = LeftPaddedPromptTokenizer
    prompt = PROMPT

    def build_modules(self) -> None:
        super().build_modules()
        self.action_queries = nn.Embedding(self.arch["num_queries"], self.cfg.hidden_size)

    def build_llm(self) -> nn.Module:
        from transformers import Qwen2Config, Qwen2Model

        return Qwen2Model(Qwen2Config(**self.arch["text_config"]))

    def build_action_head(self) -> nn.Module:
        return ProActionHead(self.cfg.hidden_size, self.arch["head_blocks"], self.cfg.chunk_size)

    def run_llm(self, visual_tokens: torch.Tensor, batch: dict[str, torch.Tensor]) -> LLMOutput:
        emb = self.llm.get_input_embeddings()
        text = emb(batch["text_ids"])
        b = text.shape[0]
        queries = self.action_queries.weight.unsqueeze(0).expand(b, -1, -1)
        stop = emb(torch.full((b, 1), self.arch.get("stop_id", 2), dtype=torch.long, device=text.device))
        embeds, segments = concat_segments([("bos", text[:, :1]), ("visual", visual_tokens), ("text", text[:, 1:]),
                                            ("query", queries), ("stop", stop)])
        mask = torch.ones(b, embeds.shape[1], dtype=torch.long, device=embeds.device)
        mask[:, segments["bos"]] = batch["text_mask"][:, :1]
        mask[:, segments["text"]] = batch["text_mask"][:, 1:]
        out = self.llm(inputs_embeds=embeds, attention_mask=mask, position_ids=positions(mask),
                       output_hidden_states=True, use_cache=False)
        proprio = self.proprio_projector(batch[K.PROPRIO].to(text.dtype)).unsqueeze(1)
        return LLMOutput(tuple(out.hidden_states), segments, mask, extras={"proprio": proprio})
