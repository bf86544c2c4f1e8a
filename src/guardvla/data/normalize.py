"""Action and proprio normalisation, saved beside every model (no hidden preprocessing state).

Actions are mapped to [-1, 1] with the 1st/99th percentile bounds (OpenVLA-OFT's BOUNDS_Q99) and clipped;
dimensions that never move in the data (Meta-World's rotation deltas, a gripper command that is always +1)
normalise to 0 and unnormalise to their constant value. Proprio is standardised with mean and std.
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from guardvla import constants as K
from guardvla.config import GuardVLAError

_EPS = 1e-6


@dataclass(frozen=True)
class Normalizer:
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    proprio_mean: tuple[float, ...]
    proprio_std: tuple[float, ...]

    @classmethod
    def from_stats(cls, stats: dict[str, Any]) -> "Normalizer":
        a, p = stats[K.ACTION], stats[K.PROPRIO]
        return cls(tuple(a["q01"]), tuple(a["q99"]), tuple(p["mean"]), tuple(p["std"]))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Normalizer":
        """From to_dict's map, checked: each field as many finite numbers as the action or proprio has."""

        if not isinstance(d, dict):
            raise GuardVLAError(f"normalizer statistics must be a map, got {type(d).__name__}")
        out = []
        for k, dim in (("action_low", K.ACTION_DIM), ("action_high", K.ACTION_DIM), ("proprio_mean", K.PROPRIO_DIM),
                       ("proprio_std", K.PROPRIO_DIM)):
            v = d.get(k)
            ok = isinstance(v, (list, tuple)) and len(v) == dim and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
            if not ok:
                raise GuardVLAError(f"normalizer statistics: {k} must be {dim} finite numbers")
            out.append(tuple(float(x) for x in v))
        return cls(*out)

    def to_dict(self) -> dict[str, list[float]]:
        return {k: list(getattr(self, k)) for k in ("action_low", "action_high", "proprio_mean", "proprio_std")}

    def _bounds(self, like):
        lo = np.asarray(self.action_low, dtype=np.float32)
        hi = np.asarray(self.action_high, dtype=np.float32)
        if isinstance(like, torch.Tensor):
            return torch.as_tensor(lo, device=like.device), torch.as_tensor(hi, device=like.device)
        return lo, hi

    def normalize_action(self, a):
        lo, hi = self._bounds(a)
        span = hi - lo
        live = span > _EPS
        scale = np.where(live, span, 1.0) if not isinstance(a, torch.Tensor) else torch.where(live, span, torch.ones_like(span))
        out = 2 * (a - lo) / scale - 1
        out = out * live
        return out.clip(-1, 1)

    def unnormalize_action(self, a):
        lo, hi = self._bounds(a)
        live = (hi - lo) > _EPS
        out = (a.clip(-1, 1) + 1) / 2 * (hi - lo) + lo
        return out * live + lo * ~live  # a constant dimension comes back as its constant

    def normalize_proprio(self, p):
        mean = np.asarray(self.proprio_mean, dtype=np.float32)
        std = np.asarray(self.proprio_std, dtype=np.float32) + _EPS
        if isinstance(p, torch.Tensor):
            mean, std = torch.as_tensor(mean, device=p.device), torch.as_tensor(std, device=p.device)
        return (p - mean) / std
