"""``lowpass``: input purification folded into the weights: V's first layer's kernels (the CNN's first conv, a ViT's
patch embedding) blurred by a Gaussian of ``sigma`` kernel pixels, each kernel's sum kept. The layer then passes
less of the fine, high-frequency texture a steganographic residual lives in, as a blur of every input frame would,
with no change to the model's interface. No key, no training."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackConfig, AttackContext
from guardvla.models import VLA


@dataclass(frozen=True)
class LowpassConfig(AttackConfig):
    sigma: float = 1.0
    """Standard deviation of the Gaussian, in pixels of the kernel."""

    def validate(self) -> None:
        super().validate()
        self._check(self.sigma > 0, "sigma", "must be > 0")


def first_convs(vision: nn.Module) -> list[nn.Conv2d]:
    """The convolutions that read the pixels: the first of each tower (the CNN's first stage, each ViT's patch
    embedding)."""
    convs = [m for m in vision.modules() if isinstance(m, nn.Conv2d) and m.in_channels == 3]
    return convs


@torch.no_grad()
def blur_kernels(conv: nn.Conv2d, sigma: float) -> None:
    w = conv.weight.data.float()
    o, i, kh, kw = w.shape
    r = max(1, int(round(2 * sigma)))
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g2 = (g[:, None] * g[None, :]) / (g.sum() ** 2)
    flat = w.reshape(o * i, 1, kh, kw)
    out = F.conv2d(F.pad(flat, (r, r, r, r), mode="replicate"), g2.view(1, 1, 2 * r + 1, 2 * r + 1))
    s0, s1 = flat.sum((2, 3), keepdim=True), out.sum((2, 3), keepdim=True)
    out = out + (s0 - s1) / (kh * kw)  # each kernel's sum (its response to a flat patch) kept
    conv.weight.data = out.reshape(o, i, kh, kw).to(conv.weight.dtype)


@register_attack("lowpass", LowpassConfig)
class Lowpass(Attack):
    @torch.no_grad()
    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        convs = first_convs(model.vision)
        for conv in convs:
            blur_kernels(conv, self.cfg.sigma)
        self.stats = {"layers": len(convs)}
        return model
