"""The episode dataset format.

A dataset is a folder::

    meta.json                 format version, backend, fps, image size, views, tasks (id -> name, instruction)
    stats.json                action and proprio normalisation statistics (mean, std, min, max, q01, q99)
    episodes/<task>/ep_<init_index:05d>.npz   one successful episode, written atomically
    episodes/<task>/failed.json               init indices whose expert episode failed (skipped on resume)

Each episode ``.npz`` holds, for T steps: ``image_third`` and ``image_wrist`` uint8 (T, H, W, 3), ``proprio``
float32 (T, PROPRIO_DIM), ``action`` float32 (T, ACTION_DIM), and scalars ``task_id``, ``init_index``,
``instruction``. Observation t is the one the action t was taken in.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.io import atomic_save, atomic_write_json, readable

FORMAT_VERSION = 1
META = "meta.json"
STATS = "stats.json"
EPISODES = "episodes"


def episode_path(root: Path, task: str, init_index: int) -> Path:
    return Path(root) / EPISODES / task / f"ep_{init_index:05d}.npz"


def write_episode(path: Path, episode: dict[str, Any]) -> None:
    """Write one episode atomically (a half-written file never appears under its final name)."""
    arrays = {
        K.THIRD_PERSON: np.asarray(episode[K.THIRD_PERSON], dtype=np.uint8),
        K.WRIST: np.asarray(episode[K.WRIST], dtype=np.uint8),
        K.PROPRIO: np.asarray(episode[K.PROPRIO], dtype=np.float32),
        K.ACTION: np.asarray(episode[K.ACTION], dtype=np.float32),
        K.TASK_ID: np.int64(episode[K.TASK_ID]),
        "init_index": np.int64(episode["init_index"]),
        K.INSTRUCTION: np.array(episode[K.INSTRUCTION]),
    }
    t = arrays[K.ACTION].shape[0]
    for key in (K.THIRD_PERSON, K.WRIST, K.PROPRIO):
        if arrays[key].shape[0] != t:
            raise ValueError(f"episode field {key} has {arrays[key].shape[0]} steps, actions have {t}")
    atomic_save(Path(path), lambda tmp: np.savez_compressed(tmp, **arrays), suffix=".npz")


def read_episode(path: Path) -> dict[str, Any]:
    """One episode, checked: every field present, of its dtype and rank, the same number of steps, finite
    actions and proprio (a NaN would train to a NaN loss); np.load never unpickles (allow_pickle=False)."""

    with readable(f"episode {path}"), np.load(path, allow_pickle=False) as z:
        ep = {k: z[k] for k in z.files}
        missing = [k for k in (*K.IMAGE_KEYS, K.PROPRIO, K.ACTION, K.TASK_ID, "init_index", K.INSTRUCTION)
                   if k not in ep]
        if missing:
            raise GuardVLAError(f"episode {path} lacks {', '.join(missing)}")
        ep[K.INSTRUCTION] = str(ep[K.INSTRUCTION])
        ep[K.TASK_ID] = int(ep[K.TASK_ID])
        ep["init_index"] = int(ep["init_index"])
    t = ep[K.ACTION].shape[0] if ep[K.ACTION].ndim == 2 else -1
    want = {**{k: (np.uint8, (t, None, None, 3)) for k in K.IMAGE_KEYS}, K.PROPRIO: (np.float32, (t, K.PROPRIO_DIM)),
            K.ACTION: (np.float32, (t, K.ACTION_DIM))}
    for k, (dt, shape) in want.items():
        a = ep[k]
        if a.dtype != dt or a.ndim != len(shape) or any(w is not None and w != g for w, g in zip(shape, a.shape)):
            raise GuardVLAError(f"episode {path}: {k} is {a.dtype} {list(a.shape)}, expected {np.dtype(dt).name} "
                                f"{['T' if i == 0 else '*' if w is None else w for i, w in enumerate(shape)]} "
                                f"with the actions' T")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise GuardVLAError(f"episode {path}: {k} holds NaN or infinite values")
    if t < 1:
        raise GuardVLAError(f"episode {path} has no steps")
    return ep


@dataclass(frozen=True)
class DatasetMeta:
    backend: str
    fps: int
    image_size: int
    tasks: tuple[str, ...]
    instructions: tuple[str, ...]
    views: tuple[str, ...] = K.IMAGE_KEYS
    version: int = FORMAT_VERSION

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": self.version,
            "backend": self.backend,
            "fps": self.fps,
            "image_size": self.image_size,
            "views": list(self.views),
            "tasks": [{"id": i, "name": t, "instruction": s} for i, (t, s) in enumerate(zip(self.tasks, self.instructions))],
            "shapes": {**{v: [self.image_size, self.image_size, 3] for v in self.views},
                       K.PROPRIO: [K.PROPRIO_DIM], K.ACTION: [K.ACTION_DIM]},
            "dtypes": {**{v: "uint8" for v in self.views}, K.PROPRIO: "float32", K.ACTION: "float32"},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DatasetMeta":
        tasks = sorted(d["tasks"], key=lambda r: r["id"])
        return cls(
            backend=d["backend"],
            fps=int(d["fps"]),
            image_size=int(d["image_size"]),
            tasks=tuple(r["name"] for r in tasks),
            instructions=tuple(r["instruction"] for r in tasks),
            views=tuple(d.get("views", K.IMAGE_KEYS)),
            version=int(d.get("version", FORMAT_VERSION)),
        )


def save_meta(root: Path, meta: DatasetMeta) -> None:
    atomic_write_json(Path(root) / META, meta.to_dict())


def load_meta(root: Path) -> DatasetMeta:
    p = Path(root) / META
    if not p.is_file():
        raise GuardVLAError(f"no dataset at {root} (missing {META}); generate one with `guardvla data generate`")

    with readable(f"dataset {root}: {META}"):
        meta = DatasetMeta.from_dict(json.loads(p.read_text()))
    if meta.version != FORMAT_VERSION:
        raise GuardVLAError(f"dataset {root} has format version {meta.version}, this GuardVLA reads {FORMAT_VERSION}")
    return meta


def list_episodes(root: Path, task: str | None = None) -> list[Path]:
    base = Path(root) / EPISODES
    pattern = f"{task}/ep_*.npz" if task else "*/ep_*.npz"
    return sorted(base.glob(pattern))


def compute_stats(root: Path) -> dict[str, dict[str, list[float]]]:
    """Normalisation statistics over every episode's actions and proprio; saved as stats.json."""
    acts, props = [], []
    for p in list_episodes(root):
        ep = read_episode(p)
        acts.append(ep[K.ACTION])
        props.append(ep[K.PROPRIO])
    if not acts:
        raise GuardVLAError(f"dataset {root} has no episodes")
    out = {}
    for key, arr in ((K.ACTION, np.concatenate(acts)), (K.PROPRIO, np.concatenate(props))):
        out[key] = {
            "mean": arr.mean(0).tolist(),
            "std": arr.std(0).tolist(),
            "min": arr.min(0).tolist(),
            "max": arr.max(0).tolist(),
            "q01": np.quantile(arr, 0.01, axis=0).tolist(),
            "q99": np.quantile(arr, 0.99, axis=0).tolist(),
        }
    atomic_write_json(Path(root) / STATS, out)
    return out


def load_stats(root: Path) -> dict[str, dict[str, list[float]]]:
    p = Path(root) / STATS
    if not p.is_file():
        raise GuardVLAError(f"dataset {root} has no {STATS}; finish generation with `guardvla data generate`")

    with readable(f"dataset {root}: {STATS}"):
        stats = json.loads(p.read_text())
        for key, dim in ((K.ACTION, K.ACTION_DIM), (K.PROPRIO, K.PROPRIO_DIM)):
            for stat in ("mean", "std", "min", "max", "q01", "q99"):
                v = np.asarray(stats[key][stat], dtype=np.float64)
                if v.shape != (dim,) or not np.isfinite(v).all():
                    raise GuardVLAError(f"dataset {root}: {STATS} {key}.{stat} is not {dim} finite numbers")
    return stats
