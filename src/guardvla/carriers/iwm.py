"""Glue for the invisible-watermark package (optional extra ``guardvla[iwm]``).

Its public API refuses frames under 256 x 256, so the embedder classes are called directly, at a working size:
the frame is resized up to ``work_size``, watermarked there, and only the residual is resized back and added
to the original frame; decoding resizes up the same way. Per frame, on numpy (the package is OpenCV based).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from guardvla.carriers.base import Carrier, CarrierConfig
from guardvla.config import ConfigError


@dataclass(frozen=True)
class IwmConfig(CarrierConfig):
    work_size: int = 256
    """Side the frame is resized to for embedding and decoding (the package's minimum is 256)."""

    def validate(self) -> None:
        super().validate()
        self._check(self.work_size >= 64, "work_size", "must be >= 64")


def require(name: str):
    try:
        import imwatermark  # noqa: F401
    except ImportError:
        raise ConfigError(f"carrier {name!r} needs the optional extra: pip install 'guardvla[iwm]'") from None


class IwmCarrier(Carrier):
    """Base of the invisible-watermark carriers: they decode, take no key, and need the optional extra."""

    has_decoder = True
    keyed = False

    def __init__(self, cfg: IwmConfig):
        require(self.name)
        super().__init__(cfg)


def resize(x: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(N, 3, H, W) float -> (N, 3, h, w), bilinear with antialiasing."""
    if x.shape[-2:] == (h, w):
        return x
    return F.interpolate(x, size=(h, w), mode="bilinear", antialias=True, align_corners=False)


def embed_via(x: torch.Tensor, size: int, embed_bgr_uint8) -> torch.Tensor:
    """Embed each frame at ``size`` with ``embed_bgr_uint8`` (H, W, 3 BGR uint8 -> same); add the residual back."""
    n, _, h, w = x.shape
    up = resize(x, size, size)
    up8 = (up * 255).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    marked = np.stack([embed_bgr_uint8(np.ascontiguousarray(f[..., ::-1]))[..., ::-1] for f in up8])
    resid_up = torch.from_numpy(marked.astype(np.float32) / 255).permute(0, 3, 1, 2) - up8_to_float(up8)
    return (x + resize(resid_up, h, w)).clamp(0, 1)


def up8_to_float(up8: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(up8.astype(np.float32) / 255).permute(0, 3, 1, 2)


def decode_via(x: torch.Tensor, size: int, decode_bgr_uint8) -> np.ndarray:
    up = resize(x, size, size)
    up8 = (up * 255).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return np.stack([np.asarray(decode_bgr_uint8(np.ascontiguousarray(f[..., ::-1]))) for f in up8])
