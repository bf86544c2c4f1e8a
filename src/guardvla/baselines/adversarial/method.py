"""``adversarial``: adversarial-example verification, RoboticAttack-style (an untargeted universal perturbation).

One image perturbation delta (L_inf <= ``eps``, shared by every frame and both views, so it acts like a patch that
could be shown to any suspect) is crafted on the protected model by signed-gradient ascent of its action chunks'
L1 deviation from its own clean actions, over the crafting frames. On a suspect, over other frames, an attack
succeeds on a frame when the suspect's action chunk moves by more than ``success_l1`` (mean absolute deviation,
normalised units, where the data span [-1, 1]) from its clean chunk: the attack success rate ``asr``. The idea being
tested: a perturbation crafted on the protected model transfers best to its copies.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from guardvla.baselines import register_baseline
from guardvla.baselines.base import Baseline, BaselineConfig, actions
from guardvla.guard.trigger import Frames
from guardvla.models import VLA


@dataclass(frozen=True)
class AdversarialConfig(BaselineConfig):
    eps: float = 16 / 255
    steps: int = 40
    lr: float = 2 / 255
    """Step of the signed-gradient ascent."""
    success_l1: float = 0.1
    """A frame's attack succeeds when the suspect's action chunk moves by more than this (mean |.|)."""

    def validate(self) -> None:
        super().validate()
        self._check(0 < self.eps <= 1, "eps", "must be in (0, 1]")
        self._check(self.steps >= 0, "steps", "must be >= 0")
        self._check(self.lr > 0, "lr", "must be > 0")
        self._check(self.success_l1 > 0, "success_l1", "must be > 0")


def _apply(delta: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
    return (images.float() / 255.0 + delta).clamp(0, 1)


@register_baseline("adversarial", AdversarialConfig)
class Adversarial(Baseline):
    metric = "asr"

    def build(self, protected: VLA, crafting: Frames, scoring: Frames) -> None:
        c, frames = self.cfg, crafting
        for p in protected.parameters():
            p.requires_grad_(False)
        with torch.no_grad():
            clean = actions(protected, frames, batch_size=c.batch_size)
        shape = (1, 1, *frames.images.shape[2:])  # one delta for every frame and view
        gen = torch.Generator().manual_seed(c.seed)
        delta = (torch.rand(shape, generator=gen) * 2 - 1) * c.eps  # a random start: |.|'s gradient at 0 is 0
        for _ in range(c.steps):
            idx = torch.randperm(len(frames), generator=gen)[: c.batch_size]
            part = frames.take(idx.numpy())
            delta.requires_grad_(True)
            a = actions(protected, part, _apply(delta, part.images), grad=True, batch_size=c.batch_size)
            (grad,) = torch.autograd.grad((a - clean[idx]).abs().mean(), delta)
            with torch.no_grad():
                delta = (delta + c.lr * grad.sign()).clamp(-c.eps, c.eps)
        self.state = {"delta": delta.detach(), "frames": scoring}

    @torch.no_grad()
    def score(self, suspect: VLA) -> dict[str, float]:
        frames = self.state["frames"]
        clean = actions(suspect, frames, batch_size=self.cfg.batch_size)
        adv = actions(suspect, frames, _apply(self.state["delta"], frames.images), batch_size=self.cfg.batch_size)
        dev = (adv - clean).abs().mean(dim=(1, 2))
        return {"asr": float((dev > self.cfg.success_l1).float().mean()), "deviation": float(dev.mean())}
