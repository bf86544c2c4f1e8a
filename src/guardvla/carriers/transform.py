"""Clean, watermarked and noise views of an episode dataset, applied on the fly to training batches.

``SecretTransform`` is a trainer ``batch_transform``: it embeds the owner's secret (mode ``owner``, the
watermarked model's data, Eq. 3), a random other secret per observation (mode ``noise``, Eq. 5), or nothing
(mode ``clean``, Eq. 4) into the chosen camera views of a raw batch (uint8 images (B, NV, 3, H, W)). Noise
secrets come from the eligible pool (secrets.eligible_noise_secrets) and are drawn with the trainer's seeded
generator, so a run stays reproducible.
"""

from __future__ import annotations

from typing import Sequence

import torch

from guardvla import constants as K
from guardvla.carriers.base import Carrier
from guardvla.carriers.secrets import Message
from guardvla.config import ConfigError

MODES = ("clean", "owner", "noise")


class SecretTransform:
    def __init__(self, carrier: Carrier, mode: str, owner: Message, noise_pool: Sequence[Message] = (),
                 views: Sequence[str] = K.IMAGE_KEYS):
        if mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES} (got {mode!r})")
        if mode == "noise" and not noise_pool:
            raise ConfigError("mode 'noise' needs a non-empty pool of noise secrets")
        bad = [v for v in views if v not in K.IMAGE_KEYS]
        if bad or not views:
            raise ConfigError(f"views must be a non-empty subset of {K.IMAGE_KEYS} (got {list(views)})")
        self.carrier, self.mode, self.owner = carrier, mode, owner
        self.noise_pool = list(noise_pool)
        self.view_index = [K.IMAGE_KEYS.index(v) for v in views]

    def messages(self, n: int, gen: torch.Generator | None) -> list[Message]:
        if self.mode == "owner":
            return [self.owner] * n
        idx = torch.randint(0, len(self.noise_pool), (n,), generator=gen)
        return [self.noise_pool[i] for i in idx.tolist()]

    def __call__(self, batch: dict, gen: torch.Generator | None = None) -> dict:
        if self.mode == "clean":
            return batch
        images = batch["images"].clone()  # (B, NV, 3, H, W) uint8
        b = images.shape[0]
        msgs = self.messages(b, gen)  # one secret per observation, shared by its views
        for v in self.view_index:
            frames = images[:, v].permute(0, 2, 3, 1)  # (B, H, W, 3)
            images[:, v] = self.carrier.embed_many(frames, msgs).permute(0, 3, 1, 2)
        return {**batch, "images": images}
