"""stegastamp: the learned carrier. Weights come from ``guardvla carriers train-stegastamp`` (a folder with
``stegastamp.safetensors`` and ``stegastamp.json``), named by the config's ``weights`` path; the package ships
trained weights only once they reach 99% bit accuracy at 35 dB or more on held-out frames (``weights/``: those of
``benchmarks/stegastamp_train.py``, which did).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from guardvla.carriers import register_carrier
from guardvla.carriers.base import Carrier, CarrierConfig, to_float_batch
from guardvla.carriers.secrets import Message
from guardvla.carriers.stegastamp.model import StampDecoder, StampEncoder
from guardvla.config import ConfigError

WEIGHTS = "stegastamp.safetensors"
META = "stegastamp.json"


@dataclass(frozen=True)
class StegaStampConfig(CarrierConfig):
    weights: str = ""
    """Folder written by ``guardvla carriers train-stegastamp`` (empty: the shipped weights, if any)."""
    strength: float = 1.0
    """Multiplies the encoder's residual at embedding time (1 = as trained)."""

    def validate(self) -> None:
        super().validate()
        self._check(0 < self.strength <= 4, "strength", "must be in (0, 4]")


def shipped_weights() -> Path | None:
    p = Path(__file__).parent / "weights"
    return p if (p / WEIGHTS).is_file() else None


@register_carrier("stegastamp", StegaStampConfig)
class StegaStamp(Carrier):
    has_decoder = True
    keyed = False  # the secret is what the networks learned to hide; they take no key

    def __init__(self, cfg: StegaStampConfig):
        super().__init__(cfg)
        folder = Path(cfg.weights) if cfg.weights else shipped_weights()
        if folder is None or not (folder / WEIGHTS).is_file():
            raise ConfigError("carrier 'stegastamp' has no trained weights: run `guardvla carriers train-stegastamp "
                              "--dataset DIR --out DIR` and pass --set weights=DIR")
        from safetensors.torch import load_file

        meta = json.loads((folder / META).read_text())
        if meta["bits"] != cfg.message_bits:
            raise ConfigError(f"stegastamp weights in {folder} carry {meta['bits']} bits, config asks for "
                              f"{cfg.message_bits}")
        self.meta = meta
        self.encoder = StampEncoder(meta["bits"], meta["width"]).eval()
        self.decoder = StampDecoder(meta["bits"], meta["width"]).eval()
        state = load_file(str(folder / WEIGHTS))
        self.encoder.load_state_dict({k[4:]: v for k, v in state.items() if k.startswith("enc.")})
        self.decoder.load_state_dict({k[4:]: v for k, v in state.items() if k.startswith("dec.")})

    @torch.no_grad()
    def _embed(self, x: torch.Tensor, m: Message) -> torch.Tensor:
        msg = torch.tensor(m, dtype=torch.float32)[None].expand(x.shape[0], -1)
        r = self.encoder(x, msg, self.meta["max_residual"]) * self.cfg.strength
        return (x + r).clamp(0, 1)

    @torch.no_grad()
    def decode(self, images) -> np.ndarray:
        x, _, _ = to_float_batch(images)
        return (self.decoder(x) > 0).long().numpy()
