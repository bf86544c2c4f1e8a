"""warp: a WaNet-style smooth warp derived from the secret (the paper's carrier for pi0.5).

A ``grid`` x ``grid`` field of control offsets in [-1, 1] is drawn from a generator seeded by (key, message),
normalised to mean absolute value 1, upsampled bicubically to the frame and scaled by ``strength / H`` in the
normalised [-1, 1] coordinates, WaNet's convention (a control value of 1 moves a pixel by strength / 2); the frame is resampled along identity + field (``grid_sample``). There is no
decoder: the warp is for the model to learn, not to read back. ``similarity`` is the cosine between two
messages' control fields, used to keep noise secrets away from the owner's warp.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F

from guardvla.carriers import register_carrier
from guardvla.carriers.base import Carrier, CarrierConfig, to_float_batch
from guardvla.carriers.secrets import Message


@dataclass(frozen=True)
class WarpConfig(CarrierConfig):
    grid: int = 4
    """Control-grid size k (WaNet: 4)."""
    strength: float = 0.5
    """WaNet's s: displacement strength / H in normalised coordinates, i.e. strength / 2 pixels per unit."""

    def validate(self) -> None:
        super().validate()
        self._check(2 <= self.grid <= 32, "grid", "must be in [2, 32]")
        self._check(0 < self.strength <= 8, "strength", "must be in (0, 8]")


@register_carrier("warp", WarpConfig)
class Warp(Carrier):
    has_decoder = False

    def control(self, m: Message) -> torch.Tensor:
        """The (2, grid, grid) control offsets of message m, mean |value| 1."""
        return _control(self.cfg.key, m, self.cfg.grid)

    def displacement(self, m: Message, h: int, w: int) -> torch.Tensor:
        """(H, W, 2) displacement in normalised [-1, 1] grid units."""
        up = F.interpolate(self.control(m)[None], size=(h, w), mode="bicubic", align_corners=True)[0]
        return up.permute(1, 2, 0) * (self.cfg.strength / h)

    def _embed(self, x: torch.Tensor, m: Message) -> torch.Tensor:
        n, _, h, w = x.shape
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        grid = (torch.stack([xs, ys], -1) + self.displacement(m, h, w)).clamp(-1, 1)
        return F.grid_sample(x, grid[None].expand(n, -1, -1, -1), mode="bilinear", padding_mode="border",
                             align_corners=True)

    def field(self, images, message) -> np.ndarray:
        """The displacement field in pixels (N, H, W, 2), the same for every frame of this size."""
        x, _, _ = to_float_batch(images)
        n, _, h, w = x.shape
        d = self.displacement(self.message(message), h, w) * torch.tensor([w, h]) / 2.0
        return d[None].expand(n, -1, -1, -1).numpy()

    def similarity(self, a: Message, b: Message) -> float:
        ca, cb = self.control(a).flatten(), self.control(b).flatten()
        return float(torch.dot(ca, cb) / (ca.norm() * cb.norm()))


@lru_cache(maxsize=256)
def _control(key: int, m: Message, grid: int) -> torch.Tensor:
    seed = int.from_bytes(hashlib.sha256(f"warp:{key}:{''.join(map(str, m))}".encode()).digest()[:8], "little")
    g = torch.Generator().manual_seed(seed % (2**63))
    c = torch.rand(2, grid, grid, generator=g) * 2 - 1
    return c / c.abs().mean()
