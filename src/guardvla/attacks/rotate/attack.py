"""``rotate``: a ViT's residual stream rotated by a random orthogonal map (fixing the all-ones direction), every
LayerNorm's gain and bias folded into the layers that read it first, the last one's into the projector with the
inverse rotation: no action changes. ViT backbones only (a CNN ends in GroupNorm + GELU: ``permute``)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackConfig, AttackContext
from guardvla.attacks.symmetry import generator, rotate_vit
from guardvla.models import VLA


@dataclass(frozen=True)
class RotateConfig(AttackConfig):
    pass


@register_attack("rotate", RotateConfig)
class Rotate(Attack):
    @torch.no_grad()
    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        self.stats = rotate_vit(model, generator(self.cfg.seed))
        return model
