"""``fingerprint``: IPGuard-style fingerprinting, adapted from classifiers to action chunks.

IPGuard takes data points near the protected classifier's decision boundary (its two top logits nearly equal) as
fingerprints, and a suspect that classifies them as the protected model does is taken for a copy. A VLA's
decisions of that kind are the signs of its delta actions (move left or right, up or down, close or open the
gripper: the raw value 0 is the boundary). Each fingerprint is a dataset frame whose images are perturbed (L_inf
<= ``eps``, ``steps`` of signed-gradient descent) until the protected model's first action sits at that boundary
in every dimension the data move (constant dimensions, such as a Meta-World gripper that never changes, carry no
decision); the protected model's action chunks on them are kept. A suspect's scores on the fingerprints:
``similarity`` (mean cosine similarity of its action chunks to the protected model's, the paper's Table 8
metric), ``matching_rate`` (the fraction of first-action decisions whose sign agrees: IPGuard's own) and the mean
L1 distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from guardvla import constants as K
from guardvla.baselines import register_baseline
from guardvla.baselines.base import Baseline, BaselineConfig, actions
from guardvla.guard.trigger import Frames
from guardvla.models import VLA


@dataclass(frozen=True)
class FingerprintConfig(BaselineConfig):
    eps: float = 8 / 255
    """L_inf bound of the perturbation, in [0, 1] pixel units."""
    steps: int = 20

    def validate(self) -> None:
        super().validate()
        self._check(0 < self.eps <= 1, "eps", "must be in (0, 1]")
        self._check(self.steps >= 0, "steps", "must be >= 0")


def decision_boundary(model: VLA) -> tuple[torch.Tensor, torch.Tensor]:
    """(the normalised value of the raw action 0 per dimension, which dimensions move in the data)."""
    if model.normalizer is None:
        return torch.zeros(K.ACTION_DIM), torch.ones(K.ACTION_DIM, dtype=torch.bool)
    n = model.normalizer
    b = torch.as_tensor(n.normalize_action(np.zeros(K.ACTION_DIM, dtype=np.float32)), dtype=torch.float32)
    live = torch.as_tensor(np.asarray(n.action_high) - np.asarray(n.action_low) > 1e-6)
    return b, live


@register_baseline("fingerprint", FingerprintConfig)
class Fingerprint(Baseline):
    metric = "similarity"

    def build(self, protected: VLA, crafting: Frames, scoring: Frames) -> None:
        """The fingerprints are the crafted frames themselves (IPGuard queries its boundary points)."""
        c, frames = self.cfg, crafting
        b, live = decision_boundary(protected)
        x0 = frames.images.float() / 255.0
        x = x0.clone()
        for p in protected.parameters():
            p.requires_grad_(False)

        def gap(a: torch.Tensor) -> torch.Tensor:  # per frame: distance of the first action to the boundary
            return ((a[:, 0] - b) ** 2)[:, live].sum(1)

        step = 2.5 * c.eps / max(c.steps, 1)
        for _ in range(c.steps):
            x.requires_grad_(True)
            (grad,) = torch.autograd.grad(gap(actions(protected, frames, x, grad=True, batch_size=c.batch_size)).sum(), x)
            with torch.no_grad():
                x = (x - step * grad.sign()).clamp(x0 - c.eps, x0 + c.eps).clamp(0, 1)
        x = x.detach()
        with torch.no_grad():
            ref = actions(protected, frames, x, batch_size=c.batch_size)
            before = actions(protected, frames, x0, batch_size=c.batch_size)
        self.state = {"frames": frames, "images": x, "reference": ref, "boundary": b, "live": live,
                      "boundary_gap": float(gap(ref).sqrt().mean()), "boundary_gap_before": float(gap(before).sqrt().mean())}

    @torch.no_grad()
    def score(self, suspect: VLA) -> dict[str, float]:
        s = self.state
        a = actions(suspect, s["frames"], s["images"], batch_size=self.cfg.batch_size)
        ref = s["reference"]
        cos = F.cosine_similarity(a.flatten(1), ref.flatten(1), dim=1)
        b, live = s["boundary"], s["live"]
        match = ((a[:, 0] > b) == (ref[:, 0] > b))[:, live].float()
        return {"similarity": float(cos.mean()), "matching_rate": float(match.mean()),
                "l1": float((a - ref).abs().mean())}
