"""stego-residual: a keyed spread-spectrum residual whose amplitude follows the local texture of each image.

Each bit i has a keyed pseudo-random +-1 pattern P_i made of ``chip`` x ``chip`` pixel blocks (seeded by the key,
the bit index and the frame size). The message's code is c = sum_i (2 m_i - 1) P_i / sqrt(L); the residual is
r = (amplitude / 255) * T(x) * c on the luma of every channel, with T(x) the local standard deviation of the
frame normalised to mean 1 and clipped to [texture_min, texture_max]: stronger in textured regions, weaker in
flat ones, so the residual is sample-specific as the paper's embedder is. Decoding correlates the high-passed
luma with each P_i; a positive correlation reads 1.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F

from guardvla.carriers import register_carrier
from guardvla.carriers.base import Carrier, CarrierConfig, to_float_batch
from guardvla.carriers.secrets import Message

_LUMA = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)


@dataclass(frozen=True)
class StegoResidualConfig(CarrierConfig):
    amplitude: float = 2.0
    """RMS of the residual in grey levels (of 255) before texture scaling."""
    chip: int = 0
    """Side of the pattern blocks in pixels; 0 = about 1/48 of the frame side (2 px at 96, 5 px at 224)."""
    texture_min: float = 0.5
    texture_max: float = 2.0
    texture_window: int = 5

    def validate(self) -> None:
        super().validate()
        self._check(0 < self.amplitude <= 32, "amplitude", "must be in (0, 32]")
        self._check(self.chip >= 0, "chip", "must be >= 0")
        self._check(0 < self.texture_min <= 1 <= self.texture_max, "texture_min",
                    "and texture_max must satisfy 0 < texture_min <= 1 <= texture_max")
        self._check(self.texture_window % 2 == 1, "texture_window", "must be odd")


@register_carrier("stego-residual", StegoResidualConfig)
class StegoResidual(Carrier):
    has_decoder = True

    def chip_size(self, h: int, w: int) -> int:
        return self.cfg.chip or max(2, round(min(h, w) / 48))

    def patterns(self, h: int, w: int) -> torch.Tensor:
        """The keyed +-1 patterns (L, H, W) for frames of this size."""
        return _patterns(self.cfg.key, self.cfg.message_bits, h, w, self.chip_size(h, w))

    def texture(self, x: torch.Tensor) -> torch.Tensor:
        """T(x): (N, 1, H, W) local std of the luma, mean 1 per frame, clipped."""
        y = (x * _LUMA).sum(1, keepdim=True)
        k = self.cfg.texture_window
        mu = F.avg_pool2d(y, k, 1, k // 2, count_include_pad=False)
        var = F.avg_pool2d(y * y, k, 1, k // 2, count_include_pad=False) - mu * mu
        std = var.clamp_min(0).sqrt()
        std = std / std.mean(dim=(2, 3), keepdim=True).clamp_min(1e-6)
        return std.clamp(self.cfg.texture_min, self.cfg.texture_max)

    def code(self, m: Message, h: int, w: int) -> torch.Tensor:
        s = torch.tensor([2.0 * b - 1.0 for b in m]).view(-1, 1, 1)
        return (s * self.patterns(h, w)).sum(0) / math.sqrt(len(m))

    def _embed(self, x: torch.Tensor, m: Message) -> torch.Tensor:
        h, w = x.shape[-2:]
        r = (self.cfg.amplitude / 255.0) * self.texture(x) * self.code(m, h, w)
        return (x + r).clamp(0, 1)

    def correlations(self, images) -> np.ndarray:
        """Per-bit correlation of the high-passed luma with each pattern (N, L); the sign is the bit."""
        x, _, _ = to_float_batch(images)
        h, w = x.shape[-2:]
        y = (x * _LUMA).sum(1, keepdim=True)
        k = 2 * self.chip_size(h, w) + 1
        hp = y - F.avg_pool2d(y, k, 1, k // 2, count_include_pad=False)
        p = self.patterns(h, w)
        return torch.einsum("nhw,lhw->nl", hp[:, 0], p).numpy() / (h * w)

    def decode(self, images) -> np.ndarray:
        return (self.correlations(images) > 0).astype(np.int64)


def pattern_seed(key: int, h: int, w: int) -> int:
    """The patterns' generator seed: small keys as they always were (key 0 is the paper preset's public default);
    a key of 32 bits or more (a drawn 128-bit key) through 64 bits of sha256, so that all its bits count."""
    if key < 2 ** 32:
        return key * 1_000_003 + h * 1_009 + w
    return int.from_bytes(hashlib.sha256(f"stego-residual:{key}:{h}:{w}".encode()).digest()[:8], "little") % 2 ** 63


@lru_cache(maxsize=64)
def _patterns(key: int, bits: int, h: int, w: int, chip: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(pattern_seed(key, h, w))
    hc, wc = -(-h // chip), -(-w // chip)
    p = torch.randint(0, 2, (bits, hc, wc), generator=g).float() * 2 - 1
    p = p.repeat_interleave(chip, 1).repeat_interleave(chip, 2)[:, :h, :w]
    return p.contiguous()
