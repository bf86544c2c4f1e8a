"""``widen``: V made wider with channels the projector ignores, then permuted: no action changes.

On the CNN every stage's channels are duplicated inside their GroupNorm group (each group's mean and variance
stay; the next conv splits its weight between the copies at random); the last stage's copies get a random
GroupNorm affine and no projector weight: dummy channels, correlated with the real ones. On a ViT the residual
stream is doubled the same way (every channel twice: each LayerNorm's mean and variance stay), with every
attention head and MLP unit duplicated and the readers splitting their weight; the final LayerNorm's second block
gets a random affine (dummies). The widened model is a checkpoint of twice the ``vision_width`` (a ViT's width
must be a multiple of 64, so that twice the width has twice the heads)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackConfig, AttackContext
from guardvla.attacks.symmetry import generator, widen_cnn, widen_vit
from guardvla.models import VLA
from guardvla.models.vision import SmallCNN


@dataclass(frozen=True)
class WidenConfig(AttackConfig):
    dummy_scale: float = 1.0
    """Scale of the dummy channels' random GroupNorm gains, relative to the real channels' (signs random)."""

    def validate(self) -> None:
        super().validate()
        self._check(self.dummy_scale > 0, "dummy_scale", "must be > 0")


@register_attack("widen", WidenConfig)
class Widen(Attack):
    @torch.no_grad()
    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        gen = generator(self.cfg.seed)
        if isinstance(model.vision, SmallCNN):
            self.stats = widen_cnn(model, gen, self.cfg.dummy_scale)
        else:
            self.stats = widen_vit(model, gen)
        model.cfg = dataclasses.replace(model.cfg, vision_width=2 * model.cfg.vision_width)
        return model
