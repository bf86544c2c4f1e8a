"""In-memory action-chunk loader over an episode dataset.

Sample t of an episode gives the observation at t and the action chunk a[t : t + chunk] (the last action is
repeated past the episode's end), normalised with the dataset's statistics. Batches are drawn with a seeded
generator, so a run is reproducible from its seed, and the sampler state is part of a training checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.data import format as F
from guardvla.data.normalize import Normalizer


class ChunkDataset:
    def __init__(self, root: str | Path, chunk_size: int = 8, tasks: tuple[str, ...] | None = None,
                 max_episodes_per_task: int | None = None, normalizer: Normalizer | None = None):
        """``normalizer``: the statistics to normalise with (default: the dataset's own; another dataset's to
        read these episodes as models trained on that one see them)."""
        self.root = Path(root)
        self.meta = F.load_meta(self.root)
        self.normalizer = normalizer or Normalizer.from_stats(F.load_stats(self.root))
        self.chunk_size = chunk_size
        wanted = tasks or self.meta.tasks
        unknown = [t for t in wanted if t not in self.meta.tasks]
        if unknown:
            raise GuardVLAError(f"dataset {root} has no task(s) {unknown} (it has {list(self.meta.tasks)})")
        images, proprio, chunks, instr = [], [], [], []
        for task in wanted:
            paths = F.list_episodes(self.root, task)[:max_episodes_per_task]
            for p in paths:
                ep = F.read_episode(p)
                t = ep[K.ACTION].shape[0]
                idx = np.minimum(np.arange(t)[:, None] + np.arange(chunk_size)[None, :], t - 1)
                chunks.append(ep[K.ACTION][idx])
                images.append(np.stack([ep[K.THIRD_PERSON], ep[K.WRIST]], axis=1))  # (T, NV, H, W, 3)
                proprio.append(ep[K.PROPRIO])
                instr += [ep[K.INSTRUCTION]] * t
        if not images:
            raise GuardVLAError(f"dataset {root} has no episodes for tasks {list(wanted)}")
        self.images = np.concatenate(images)
        self.proprio = self.normalizer.normalize_proprio(np.concatenate(proprio)).astype(np.float32)
        self.actions = self.normalizer.normalize_action(np.concatenate(chunks)).astype(np.float32)
        self.instructions = instr
        self.num_episodes = len(images)

    def __len__(self) -> int:
        return len(self.instructions)

    @property
    def corpus(self) -> list[str]:
        return sorted(set(self.instructions))

    def batch(self, index: np.ndarray) -> dict:
        """Raw batch: images uint8 (B, NV, 3, H, W), normalised proprio and chunk, instruction strings."""
        imgs = torch.from_numpy(self.images[index]).permute(0, 1, 4, 2, 3).contiguous()
        return {"images": imgs, K.PROPRIO: torch.from_numpy(self.proprio[index]),
                "actions": torch.from_numpy(self.actions[index]),
                K.INSTRUCTION: [self.instructions[i] for i in index]}


class BatchSampler:
    """Shuffled epochs of indices from a seeded numpy generator; ``state`` / ``load_state`` for resume."""

    def __init__(self, n: int, batch_size: int, seed: int):
        self.n, self.batch_size = n, batch_size
        self.rng = np.random.default_rng(seed)
        self._perm = np.empty(0, dtype=np.int64)
        self._pos = 0

    def next(self) -> np.ndarray:
        if self._pos + self.batch_size > len(self._perm):
            self._perm = self.rng.permutation(self.n)
            self._pos = 0
        out = self._perm[self._pos : self._pos + self.batch_size]
        self._pos += self.batch_size
        return out

    def state(self) -> dict:
        return {"rng": self.rng.bit_generator.state, "perm": self._perm.tolist(), "pos": self._pos}

    def load_state(self, s: dict) -> None:
        self.rng.bit_generator.state = s["rng"]
        self._perm = np.asarray(s["perm"], dtype=np.int64)
        self._pos = int(s["pos"])
