"""``prune``: global magnitude pruning: the smallest ``sparsity`` share of all linear weights (every layer
together) is set to zero."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackConfig, AttackContext, linear_layers
from guardvla.models import VLA


@dataclass(frozen=True)
class PruneConfig(AttackConfig):
    sparsity: float = 0.5

    def validate(self) -> None:
        super().validate()
        self._check(0.0 <= self.sparsity < 1.0, "sparsity", "must be in [0, 1)")


@register_attack("prune", PruneConfig)
class Prune(Attack):
    @torch.no_grad()
    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        weights = [m.weight for m in linear_layers(model).values()]
        mags = torch.cat([w.detach().abs().flatten() for w in weights])
        k = int(self.cfg.sparsity * mags.numel())
        if k > 0:
            threshold = mags.kthvalue(k).values
            for w in weights:
                w.masked_fill_(w.abs() <= threshold, 0.0)
        zeros = sum(int((w == 0).sum()) for w in weights)
        self.stats = {"weights": int(mags.numel()), "sparsity_reached": zeros / mags.numel()}
        return model
