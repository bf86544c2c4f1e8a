"""dwtdctsvd: invisible-watermark's DWT + DCT + SVD embedder on the U channel, called at a working size.

Bits are spread over 4 x 4 blocks of the Haar approximation band; ``scale`` is the quantisation step of the
blocks' largest singular value (the package default 36). Needs ``pip install 'guardvla[iwm]'``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from guardvla.carriers import register_carrier
from guardvla.carriers.base import to_float_batch
from guardvla.carriers.iwm import IwmCarrier, IwmConfig, decode_via, embed_via
from guardvla.carriers.secrets import Message


@dataclass(frozen=True)
class DwtDctSvdConfig(IwmConfig):
    scale: int = 36
    block: int = 4

    def validate(self) -> None:
        super().validate()
        self._check(self.scale > 0, "scale", "must be > 0")
        self._check(self.block in (2, 4, 8), "block", "must be 2, 4 or 8")


@register_carrier("dwtdctsvd", DwtDctSvdConfig)
class DwtDctSvd(IwmCarrier):
    def _coder(self, bits: list[int]):
        from imwatermark.dwtDctSvd import EmbedDwtDctSvd

        return EmbedDwtDctSvd(bits, wmLen=len(bits), scales=[0, self.cfg.scale, 0], block=self.cfg.block)

    def _embed(self, x: torch.Tensor, m: Message) -> torch.Tensor:
        coder = self._coder(list(m))
        return embed_via(x, self.cfg.work_size, coder.encode)

    def decode(self, images) -> np.ndarray:
        x, _, _ = to_float_batch(images)
        coder = self._coder([0] * self.cfg.message_bits)
        return decode_via(x, self.cfg.work_size, coder.decode).astype(np.int64)
