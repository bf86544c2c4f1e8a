"""``quantize``: weight-only integer quantization of every linear layer (vision, projector, LLM, action head).

backend 'torch' (the reference): each weight row is cut into groups of ``group_size`` input columns; a group is
mapped to 2^bits levels between its min and max (asymmetric; ``symmetric``: +-max|w|) and back. The attacked
checkpoint holds the dequantized weights, which is what a weight-only quantized model computes with.
backend 'torchao': torchao's ``IntxWeightOnlyConfig`` (per-group), whose dequantized weights are written back
the same way (the CPU path that runs on torch 2.13, facts.md; ``pip install torchao``). torchao needs whole
groups, so a layer whose input width is not a multiple of ``group_size`` gets the reference instead (counted in
attack.json as ``layers`` - ``torchao_layers``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackConfig, AttackContext, linear_layers
from guardvla.config import GuardVLAError
from guardvla.models import VLA


@dataclass(frozen=True)
class QuantizeConfig(AttackConfig):
    bits: int = 4
    group_size: int = 32
    """Input columns per quantization group (a row's last group may be shorter)."""
    symmetric: bool = False
    backend: str = "torch"
    """'torch' (the plain reference) or 'torchao'."""

    def validate(self) -> None:
        super().validate()
        self._check(2 <= self.bits <= 8, "bits", "must be in [2, 8]")
        self._check(self.group_size >= 2, "group_size", "must be >= 2")
        self._check(self.backend in ("torch", "torchao"), "backend", "must be 'torch' or 'torchao'")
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


@register_attack("quantize", QuantizeConfig)
class Quantize(Attack):
    def unavailable(self) -> str | None:
        import importlib.util

        if self.cfg.backend == "torchao" and importlib.util.find_spec("torchao") is None:
            return "torchao is not installed (pip install guardvla[attacks])"
        return None

    @torch.no_grad()
    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        c = self.cfg
        layers = linear_layers(model)
        ao = {n: m for n, m in layers.items() if m.in_features % c.group_size == 0} if c.backend == "torchao" else {}
        if ao:
            self._torchao(ao)
        for n, m in layers.items():
            if n not in ao:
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
