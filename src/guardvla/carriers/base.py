"""The Carrier interface: hide a fixed secret message in images, x_s = x + E(m_s, x).

``embed(images, message)`` takes a batch of frames (N, H, W, 3) or one frame (H, W, 3), uint8 or float in
[0, 1], of any size, and returns the same shape and dtype. It is deterministic for (key, message, image).
``field(images, message)`` returns what was added (the residual, or the warp's displacement field) for
inspection. ``decode(images) -> bits (N, message_bits)`` where the method has a decoder (``has_decoder``).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from guardvla.carriers.secrets import Message, parse_message
from guardvla.config import Config, ConfigError


@dataclass(frozen=True)
class CarrierConfig(Config):
    """Fields every carrier has; each carrier's folder subclasses it with its own."""

    message_bits: int = 6
    key: int = 0
    """Secret seed of the carrier's keyed patterns (part of the ownership key)."""

    def validate(self) -> None:
        self._check(1 <= self.message_bits <= 64, "message_bits", "must be in [1, 64]")
        self._check(0 <= self.key < 2 ** 256, "key", "must be in [0, 2^256)")


def to_float_batch(images) -> tuple[torch.Tensor, str, bool]:
    """Validate and convert to float (N, 3, H, W) in [0, 1]; returns the tensor, the input dtype tag, and
    whether the input was a single frame."""
    if isinstance(images, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(images))
    elif isinstance(images, torch.Tensor):
        t = images
    else:
        raise ConfigError(f"images must be a numpy array or torch tensor (got {type(images).__name__})")
    single = t.ndim == 3
    if single:
        t = t.unsqueeze(0)
    if t.ndim != 4 or t.shape[-1] != 3:
        raise ConfigError(f"images must have shape (N, H, W, 3) or (H, W, 3) (got {tuple(images.shape)})")
    if t.shape[1] < 8 or t.shape[2] < 8:
        raise ConfigError(f"images must be at least 8x8 pixels (got {t.shape[1]}x{t.shape[2]})")
    if t.dtype == torch.uint8:
        kind = "uint8"
        x = t.float() / 255.0
    elif t.dtype in (torch.float32, torch.float64, torch.float16, torch.bfloat16):
        kind = "float"
        x = t.float()
        if x.numel() and (x.min() < -1e-6 or x.max() > 1 + 1e-6):
            raise ConfigError("float images must lie in [0, 1]")
    else:
        raise ConfigError(f"images must be uint8 or float in [0, 1] (got dtype {t.dtype})")
    return x.permute(0, 3, 1, 2).contiguous(), kind, single


def from_float_batch(x: torch.Tensor, like, kind: str, single: bool):
    """Inverse of to_float_batch: back to the caller's layout, dtype and array type."""
    x = x.clamp(0, 1).permute(0, 2, 3, 1)
    if kind == "uint8":
        x = (x * 255.0).round().to(torch.uint8)
    if single:
        x = x[0]
    if isinstance(like, np.ndarray):
        out = x.numpy()
        return out if kind == "uint8" else out.astype(like.dtype, copy=False)
    return x if kind == "uint8" else x.to(like.dtype)


class Carrier(abc.ABC):
    name: str = ""
    has_decoder: bool = False
    keyed: bool = True
    """Whether ``cfg.key`` changes the embedding (invisible-watermark's methods take no key)."""

    def __init__(self, cfg: CarrierConfig):
        self.cfg = cfg

    def message(self, message: str | Sequence[int]) -> Message:
        return parse_message(message, self.cfg.message_bits)

    @abc.abstractmethod
    def _embed(self, x: torch.Tensor, m: Message) -> torch.Tensor:
        """x float (N, 3, H, W) in [0, 1] -> watermarked x, same shape."""

    def embed(self, images, message: str | Sequence[int]):
        """Frames with the message hidden in them; same shape, dtype and array type as ``images``."""
        m = self.message(message)
        x, kind, single = to_float_batch(images)
        return from_float_batch(self._embed(x, m), images, kind, single)

    def embed_many(self, images, messages: Sequence[str | Sequence[int]]):
        """One message per frame (the noise model's per-observation secrets)."""
        x, kind, single = to_float_batch(images)
        if len(messages) != x.shape[0]:
            raise ConfigError(f"{len(messages)} messages for {x.shape[0]} frames")
        out = torch.empty_like(x)
        groups: dict[Message, list[int]] = {}
        for i, msg in enumerate(messages):
            groups.setdefault(self.message(msg), []).append(i)
        for m, idx in groups.items():
            out[idx] = self._embed(x[idx], m)
        return from_float_batch(out, images, kind, single)

    def field(self, images, message: str | Sequence[int]) -> np.ndarray:
        """What embedding adds, float (N, H, W, C): the residual x_s - x by default."""
        x, _, _ = to_float_batch(images)
        return (self._embed(x, self.message(message)) - x).permute(0, 2, 3, 1).numpy()

    def decode(self, images) -> np.ndarray:
        """Recovered bits (N, message_bits)."""
        raise NotImplementedError(f"carrier {self.name!r} has no decoder")
