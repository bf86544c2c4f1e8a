"""``permute``: V's channels permuted and the projector's input columns permuted back: no action changes.

On the CNN every stage's channels move group to group (GroupNorm's groups, and channels inside each); on a ViT the
residual stream's channels move (every LayerNorm, layer scale and linear layer that reads or writes it). No
training, no key: the function-equivalence attack of the white-box watermark literature (guard/align.py is the
verifier's answer)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackConfig, AttackContext
from guardvla.attacks.symmetry import generator, permute_cnn, rotate_vit
from guardvla.models import VLA
from guardvla.models.vision import SmallCNN


@dataclass(frozen=True)
class PermuteConfig(AttackConfig):
    pass


@register_attack("permute", PermuteConfig)
class Permute(Attack):
    @torch.no_grad()
    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        gen = generator(self.cfg.seed)
        if isinstance(model.vision, SmallCNN):
            self.stats = permute_cnn(model, gen)
        else:
            self.stats = rotate_vit(model, gen, permutation=True)
        return model
