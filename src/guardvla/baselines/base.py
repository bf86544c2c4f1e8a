"""The Baseline interface: evidence of ownership from the suspect's *outputs* alone, no watermark.

A baseline is built once from the protected model (``build``: it crafts its queries on it and keeps what it needs
to compare, its "key") and then scores any suspect (``score`` -> a dict with the baseline's ``metric``, higher
meaning "more like the protected model"). It sees the suspect in benign mode only, through ``VLA.forward``.
Queries are dataset frames (``query_frames``): the baseline crafts on one seeded half and scores on the other.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from guardvla import constants as K
from guardvla.config import Config
from guardvla.data.loader import ChunkDataset
from guardvla.guard.trigger import Frames, text_batch
from guardvla.models import VLA
from guardvla.training.augment import prepare_images


@dataclass(frozen=True)
class BaselineConfig(Config):
    seed: int = 0
    queries: int = 128
    """Frames the baseline crafts its queries from (and as many others it scores on)."""
    batch_size: int = 32

    def validate(self) -> None:
        self._check(self.seed >= 0, "seed", "must be >= 0")
        self._check(self.queries > 0, "queries", "must be > 0")
        self._check(self.batch_size > 0, "batch_size", "must be > 0")


class Baseline(abc.ABC):
    name: ClassVar[str] = ""
    metric: ClassVar[str] = ""
    """The score's name in the paper's table (e.g. 'similarity', 'asr')."""

    def __init__(self, cfg: BaselineConfig):
        self.cfg = cfg
        self.state: dict[str, Any] = {}

    @abc.abstractmethod
    def build(self, protected: VLA, crafting: Frames, scoring: Frames) -> None:
        """Craft the queries on the protected model from ``crafting``; ``scoring`` are the frames a method that
        scores on fresh frames uses (``query_frames``' second half). Fills ``self.state``."""

    @abc.abstractmethod
    def score(self, suspect: VLA) -> dict[str, float]:
        """The suspect's score(s); ``self.metric`` among them."""


def actions(model: VLA, frames: Frames, images: torch.Tensor | None = None, grad: bool = False,
            batch_size: int = 64) -> torch.Tensor:
    """Benign-mode action chunks (normalised units, float32) of ``frames`` (``images``: float [0, 1] replacements
    of the frames' images, e.g. perturbed ones)."""

    model.eval()
    out = []
    for s in range(0, len(frames), batch_size):
        part = frames.take(slice(s, s + batch_size))
        x = part.images if images is None else images[s: s + batch_size]
        with torch.set_grad_enabled(grad):
            batch = {"images": prepare_images(model, x, False, 0.0, None), **text_batch(model, part)}
            out.append(model(batch).float())
    return torch.cat(out)


def query_frames(dataset: str | Path, n: int, seed: int, chunk_size: int = 8) -> tuple[Frames, Frames]:
    """Two disjoint seeded sets of ``n`` dataset frames: (crafting, scoring)."""

    ds = ChunkDataset(dataset, chunk_size=chunk_size)
    idx = np.random.default_rng(seed).choice(len(ds), size=min(2 * n, len(ds)), replace=False)
    half = len(idx) // 2
    out = []
    for part in (np.sort(idx[:half]), np.sort(idx[half:])):
        b = ds.batch(part)
        out.append(Frames(b["images"], b[K.PROPRIO], b[K.INSTRUCTION]))
    return out[0], out[1]
