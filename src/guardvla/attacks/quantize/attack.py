"""``quantize``: weight-only integer quantization of every linear layer (vision, projector, LLM, action head).

backend 'torch' (the reference): each weight row is cut into groups of ``group_size`` input columns; a group is
mapped to 2^bits levels between its min and max (asymmetric; ``symmetric``: +-max|w|) and back. The attacked
checkpoint holds the dequantized weights, which is what a weight-only quantized model computes with.
backend 'torchao': torchao's ``IntxWeightOnlyConfig`` (per-group), whose dequantized weights are written back
the same way (the CPU path that runs on torch 2.13, facts.md; ``pip install torchao``). torchao needs whole
groups, so a layer whose input width is not a multiple of ``group_size`` gets the reference instead (counted in
attack.json as ``layers`` - ``torchao_layers``).
backend 'bitsandbytes': the quantizer VLA users load models with (OpenVLA's instructions: ``load_in_4bit`` /
``load_in_8bit``; ``pip install bitsandbytes``, which runs on CPU): 4 bits through ``quantize_4bit`` (NF4 or FP4,
``quant_type``, absmax per block of ``group_size`` consecutive weights of the flattened matrix, as
``Linear4bit`` stores them), 8 bits through ``int8_vectorwise_quant`` (LLM.int8's row-wise absmax, as
``Linear8bitLt`` stores them), each dequantized back. Linear4bit computes with exactly these weights; LLM.int8
also quantizes the activations at inference, which a checkpoint of weights cannot hold.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackConfig, AttackContext, linear_layers
from guardvla.config import GuardVLAError
from guardvla.models import VLA


BACKENDS = ("torch", "torchao", "bitsandbytes")
BNB_BLOCKS = (32, 64, 128, 256, 512, 1024, 2048, 4096)


@dataclass(frozen=True)
class QuantizeConfig(AttackConfig):
    bits: int = 4
    group_size: int = 32
    """Input columns per quantization group (a row's last group may be shorter)."""
    symmetric: bool = False
    backend: str = "torch"
    """'torch' (the plain reference), 'torchao' or 'bitsandbytes' (bits 4 or 8)."""
    quant_type: str = "nf4"
    """bitsandbytes 4-bit: 'nf4' (its default for load_in_4bit in transformers' configs) or 'fp4'."""

    def validate(self) -> None:
        super().validate()
        self._check(2 <= self.bits <= 8, "bits", "must be in [2, 8]")
        self._check(self.group_size >= 2, "group_size", "must be >= 2")
        self._check(self.backend in BACKENDS, "backend", f"must be one of {', '.join(BACKENDS)}")
        self._check(self.backend != "bitsandbytes" or self.bits in (4, 8), "bits",
                    "must be 4 or 8 with backend 'bitsandbytes' (its load_in_4bit / load_in_8bit)")
        self._check(self.quant_type in ("nf4", "fp4"), "quant_type", "must be 'nf4' or 'fp4'")
        self._check(not (self.backend == "bitsandbytes" and self.symmetric), "symmetric",
                    "is not offered with backend 'bitsandbytes' (its 4-bit types and LLM.int8 are absmax)")
        self._check(self.backend != "bitsandbytes" or self.bits == 8 or self.group_size in BNB_BLOCKS,
                    "group_size", f"must be a bitsandbytes block size ({', '.join(map(str, BNB_BLOCKS))})")
        self._check(not (self.backend == "torchao" and self.symmetric), "symmetric",
                    "is not offered with backend 'torchao' here (use the torch reference)")


def fake_quantize(w: torch.Tensor, bits: int, group_size: int, symmetric: bool = False) -> torch.Tensor:
    """Quantize-dequantize a 2-D weight per group of ``group_size`` columns (same shape and dtype back)."""
    out_f, in_f = w.shape
    pad = (-in_f) % group_size
    x = F.pad(w.float(), (0, pad)).view(out_f, -1, group_size)
    valid = F.pad(torch.ones(in_f), (0, pad)).view(1, -1, group_size).bool().expand_as(x)
    big = torch.finfo(torch.float32).max
    lo = torch.where(valid, x, big).amin(-1, keepdim=True)
    hi = torch.where(valid, x, -big).amax(-1, keepdim=True)
    if symmetric:
        levels = 2 ** (bits - 1) - 1
        scale = torch.maximum(hi.abs(), lo.abs()).clamp_min(1e-12) / levels
        q = (x / scale).round().clamp(-levels - 1, levels) * scale
    else:
        levels = 2**bits - 1
        scale = (hi - lo).clamp_min(1e-12) / levels
        zero = (-lo / scale).round()
        q = ((x / scale).round() + zero).clamp(0, levels)
        q = (q - zero) * scale
    return q.view(out_f, -1)[:, :in_f].to(w.dtype)


def bnb_quantize(w: torch.Tensor, bits: int, block: int, quant_type: str = "nf4") -> torch.Tensor:
    """A weight through bitsandbytes' quantizer and back (same shape and dtype): 4 bits per block of ``block``
    weights (NF4 / FP4), or 8 bits with one absmax per row (LLM.int8's weights)."""
    try:  # (guardvla/__init__.py keeps the hub offline: bitsandbytes looks for a CPU kernel there)
        import bitsandbytes.functional as B  # optional extra: pip install bitsandbytes
    except ImportError:
        raise GuardVLAError("quantize backend 'bitsandbytes' needs bitsandbytes (pip install bitsandbytes)") from None
    x = w.detach().float().contiguous()
    if bits == 4:
        packed, state = B.quantize_4bit(x, blocksize=block, quant_type=quant_type)
        out = B.dequantize_4bit(packed, state)
    else:
        cb, scale, _ = B.int8_vectorwise_quant(x.half())
        out = cb.float() * scale.float()[:, None] / 127.0
    return out.reshape(w.shape).to(w.dtype)


@register_attack("quantize", QuantizeConfig)
class Quantize(Attack):
    def unavailable(self) -> str | None:
        import importlib.util

        if self.cfg.backend == "torchao" and importlib.util.find_spec("torchao") is None:
            return "torchao is not installed (pip install guardvla[attacks])"
        if self.cfg.backend == "bitsandbytes" and importlib.util.find_spec("bitsandbytes") is None:
            return "bitsandbytes is not installed (pip install guardvla[attacks])"
        return None

    @torch.no_grad()
    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        c = self.cfg
        layers = linear_layers(model)
        ao = {n: m for n, m in layers.items() if m.in_features % c.group_size == 0} if c.backend == "torchao" else {}
        if ao:
            self._torchao(ao)
        if c.backend == "bitsandbytes":
            for m in layers.values():
                m.weight.copy_(bnb_quantize(m.weight, c.bits, c.group_size, c.quant_type))
        for n, m in layers.items():
            if n not in ao and c.backend != "bitsandbytes":
                m.weight.copy_(fake_quantize(m.weight, c.bits, c.group_size, c.symmetric))
        self.stats = {"layers": len(layers), "weights": sum(m.weight.numel() for m in layers.values()),
                      "torchao_layers": len(ao)}
        return model

    def _torchao(self, layers) -> None:
        import copy

        try:
            from torchao.quantization import IntxWeightOnlyConfig, quantize_
            from torchao.quantization.granularity import PerGroup
        except ImportError:
            raise GuardVLAError("quantize backend 'torchao' needs torchao (pip install torchao)") from None
        dtype = getattr(torch, f"int{self.cfg.bits}")
        for m in layers.values():
            q = torch.nn.Sequential(copy.deepcopy(m))
            quantize_(q, IntxWeightOnlyConfig(weight_dtype=dtype, granularity=PerGroup(self.cfg.group_size)))
            eye = torch.eye(m.in_features, dtype=m.weight.dtype)
            bias = m.bias if m.bias is not None else 0.0
            m.weight.copy_((q(eye) - bias).T)  # the quantized layer's own weights, read through its kernel
