"""Write a watermarked or noise copy of an episode dataset to disk (resumable, atomic per episode)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from guardvla import constants as K
from guardvla.carriers.transform import SecretTransform
from guardvla.config import GuardVLAError
from guardvla.data import format as F
from guardvla.io import atomic_write_json


def apply_to_dataset(src: Path, dst: Path, transform: SecretTransform, seed: int = 0, progress: bool = True,
                     record: dict | None = None) -> Path:
    src, dst = Path(src), Path(dst)
    F.load_meta(src)  # a clear error if src is not a dataset
    if src.resolve() == dst.resolve():
        raise GuardVLAError("the watermarked copy needs another folder than its source")
    dst.mkdir(parents=True, exist_ok=True)
    for name in (F.META, F.STATS):
        shutil.copyfile(src / name, dst / name)
    episodes = F.list_episodes(src)
    gen = torch.Generator()
    for i, path in enumerate(tqdm(episodes, desc=f"{transform.mode} copy", disable=not progress, leave=False)):
        out = dst / path.relative_to(src)
        if out.is_file():
            continue
        gen.manual_seed(seed * 1_000_003 + i)  # per-episode seed: a resumed copy equals an uninterrupted one
        ep = F.read_episode(path)
        imgs = torch.from_numpy(np.stack([ep[K.THIRD_PERSON], ep[K.WRIST]], axis=1)).permute(0, 1, 4, 2, 3)
        imgs = transform({"images": imgs}, gen)["images"].permute(0, 1, 3, 4, 2).numpy()
        ep[K.THIRD_PERSON], ep[K.WRIST] = imgs[:, 0], imgs[:, 1]
        F.write_episode(out, ep)
    atomic_write_json(dst / "carrier.json", {"source": str(src), "mode": transform.mode, "seed": seed,
                                             **(record or {})})
    return dst
