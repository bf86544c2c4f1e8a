"""``noise``: Gaussian noise on every linear weight, ``std`` times that weight tensor's own standard deviation."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackConfig, AttackContext, generator, linear_layers
from guardvla.models import VLA


@dataclass(frozen=True)
class NoiseConfig(AttackConfig):
    std: float = 0.01
    """Relative to each weight tensor's standard deviation."""

    def validate(self) -> None:
        super().validate()
        self._check(self.std >= 0, "std", "must be >= 0")


@register_attack("noise", NoiseConfig)
class Noise(Attack):
    @torch.no_grad()
    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        gen = generator(self.cfg.seed)
        layers = linear_layers(model)
        for _, m in sorted(layers.items()):
            w = m.weight
            w.add_(torch.randn(w.shape, generator=gen, dtype=torch.float32).to(w.dtype) * self.cfg.std * w.std())
        self.stats = {"layers": len(layers)}
        return model
