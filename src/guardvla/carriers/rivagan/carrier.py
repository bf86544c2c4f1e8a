"""rivagan: the learned RivaGAN encoder/decoder whose ONNX weights ship in the invisible-watermark wheel.

RivaGAN carries exactly 32 bits: the L-bit message is repeated to fill them (bit j of the 32 is message bit
j mod L) and decoded by a majority vote over its copies. Called at a working size like dwtdctsvd. Needs
``pip install 'guardvla[iwm]'`` (invisible-watermark and onnxruntime).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from guardvla.carriers import register_carrier
from guardvla.carriers.base import to_float_batch
from guardvla.carriers.iwm import IwmCarrier, IwmConfig, decode_via, embed_via
from guardvla.carriers.secrets import Message
from guardvla.config import ConfigError

RIVA_BITS = 32


@dataclass(frozen=True)
class RivaGanConfig(IwmConfig):
    threshold: float = 0.52
    """Decoder output above which a bit reads 1 (the package default)."""


@register_carrier("rivagan", RivaGanConfig)
class RivaGan(IwmCarrier):
    def __init__(self, cfg: RivaGanConfig):
        super().__init__(cfg)
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            raise ConfigError("carrier 'rivagan' needs onnxruntime: pip install 'guardvla[iwm]'") from None
        from imwatermark.rivaGan import RivaWatermark

        RivaWatermark.loadModel()

    def _spread(self, m: Message) -> list[int]:
        return [m[j % len(m)] for j in range(RIVA_BITS)]

    def _embed(self, x: torch.Tensor, m: Message) -> torch.Tensor:
        from imwatermark.rivaGan import RivaWatermark

        coder = RivaWatermark(self._spread(m), RIVA_BITS, self.cfg.threshold)
        return embed_via(x, self.cfg.work_size, coder.encode)

    def decode(self, images) -> np.ndarray:
        from imwatermark.rivaGan import RivaWatermark

        x, _, _ = to_float_batch(images)
        coder = RivaWatermark([0] * RIVA_BITS, RIVA_BITS, self.cfg.threshold)
        raw = decode_via(x, self.cfg.work_size, coder.decode)  # (N, 32)
        L = self.cfg.message_bits
        votes = np.stack([raw[:, i::L].mean(1) for i in range(L)], 1)
        return (votes > 0.5).astype(np.int64)
