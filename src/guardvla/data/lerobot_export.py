"""Export an episode dataset in the LeRobot layouts (v3.0 or v2.1, views as mp4 video or as embedded images).

The inverse of data/lerobot.py, for users who train with LeRobot or openpi on demonstrations made here, and for the
tests of the import (LeRobot itself does not install beside this package: facts.md). The layout follows
LeRobot's path templates: v3.0 ``data/chunk-000/file-000.parquet`` (every episode), ``meta/tasks.parquet``,
``meta/episodes/chunk-000/file-000.parquet`` (per episode its length, frame range, and per view the video file and
the episode's offset in it), ``videos/<key>/chunk-000/file-000.mp4`` (the episodes one after another); v2.1
``data/chunk-000/episode_<i>.parquet``, ``meta/tasks.jsonl``, ``meta/episodes.jsonl``,
``videos/chunk-000/<key>/episode_<i>.mp4``. State is the format's 4-D proprio, actions its 7-D actions.
Every file is written atomically; a folder that already holds a data set is refused.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.data import format as F
from guardvla.data.lerobot import _pyarrow
from guardvla.data.video import encode
from guardvla.io import atomic_save, atomic_write_json

VIEW_KEYS = {K.THIRD_PERSON: "observation.images.image", K.WRIST: "observation.images.wrist_image"}
STATE, ACTION = "observation.state", "action"
VERSIONS = ("v3.0", "v2.1")
CHUNK = 1000
"""Files per chunk folder (LeRobot's chunks_size): v2.1's episode i lies in chunk i // CHUNK."""


def _png(a: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


def _write_parquet(path: Path, columns: dict, index: str | None = None) -> None:
    """``columns`` as a parquet file; ``index``: that column is the pandas index (what pandas writes for a
    DataFrame with a named index: LeRobot reads its tasks file's task strings from the index)."""
    pq = _pyarrow()
    import pyarrow as pa  # the lerobot extra (_pyarrow names it when missing)

    table = pa.table(columns)
    if index is not None:
        cols = [{"name": n, "field_name": n, "pandas_type": "int64" if pa.types.is_integer(table.schema.field(n).type)
                 else "unicode", "numpy_type": "int64" if pa.types.is_integer(table.schema.field(n).type)
                 else "object", "metadata": None} for n in table.column_names]
        meta = {"index_columns": [index], "column_indexes": [{"name": None, "field_name": None, "pandas_type":
                "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}], "columns": cols,
                "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
                "pandas_version": "2.2.0"}
        table = table.replace_schema_metadata({b"pandas": json.dumps(meta).encode()})
    atomic_save(path, lambda tmp: pq.write_table(table, tmp), suffix=".parquet")


def _features(size: int, video: bool, fps: int, codec: str) -> dict:
    view = {"dtype": "video" if video else "image", "shape": [size, size, 3], "names": ["height", "width", "channels"]}
    if video:
        view["info"] = {"video.height": size, "video.width": size, "video.codec": codec.replace("libsvt", ""),
                        "video.pix_fmt": "yuv420p", "video.fps": fps, "video.channels": 3, "has_audio": False}
    scalar = {"dtype": "int64", "shape": [1], "names": None}
    return {**{k: view for k in VIEW_KEYS.values()},
            STATE: {"dtype": "float32", "shape": [K.PROPRIO_DIM], "names": ["x", "y", "z", "gripper"]},
            ACTION: {"dtype": "float32", "shape": [K.ACTION_DIM], "names": ["dx", "dy", "dz", "droll", "dpitch",
                                                                          "dyaw", "gripper"]},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            **{k: scalar for k in ("frame_index", "episode_index", "index", "task_index")}}


def export_lerobot(dataset: str | Path, out: str | Path, version: str = "v3.0", video: bool = True,
                   codec: str = "libsvtav1", max_episodes: int | None = None) -> Path:
    """Write the episode dataset ``dataset`` as a LeRobot data set of ``version`` at ``out``; returns ``out``."""
    if version not in VERSIONS:
        raise GuardVLAError(f"unknown LeRobot version {version!r}; versions: {', '.join(VERSIONS)}")
    dataset, out = Path(dataset), Path(out)
    meta = F.load_meta(dataset)
    if (out / "meta" / "info.json").exists():
        raise GuardVLAError(f"{out} already holds a LeRobot data set; choose another --out")
    paths = F.list_episodes(dataset)[:max_episodes]
    if not paths:
        raise GuardVLAError(f"{dataset} holds no episodes")
    v3 = version == "v3.0"
    eps, rows, start = [], {k: [] for k in (STATE, ACTION, "timestamp", "frame_index", "episode_index", "index",
                                            "task_index", *([] if video else VIEW_KEYS.values()))}, 0
    clips = {k: [] for k in VIEW_KEYS.values()}
    for e, path in enumerate(paths):
        ep = F.read_episode(path)
        n = len(ep[K.ACTION])
        part = {STATE: ep[K.PROPRIO].tolist(), ACTION: ep[K.ACTION].tolist(),
                "timestamp": [t / meta.fps for t in range(n)], "frame_index": list(range(n)),
                "episode_index": [e] * n, "index": list(range(start, start + n)), "task_index": [ep[K.TASK_ID]] * n}
        for field, key in VIEW_KEYS.items():
            if video:
                clips[key].append(ep[field])
            else:
                part[key] = [{"bytes": _png(a), "path": None} for a in ep[field]]
        eps.append({"episode_index": e, "tasks": [meta.instructions[ep[K.TASK_ID]]], "length": n,
                    "dataset_from_index": start, "dataset_to_index": start + n})
        start += n
        if v3:
            for k, v in part.items():
                rows[k].extend(v)
        else:
            _write_parquet(out / f"data/chunk-{e // CHUNK:03d}/episode_{e:06d}.parquet", part)
    if video:
        for key, frames in clips.items():
            if v3:
                encode(out / f"videos/{key}/chunk-000/file-000.mp4", np.concatenate(frames), meta.fps, codec)
                offset = 0.0
                for ep, f in zip(eps, frames):
                    ep.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                               f"videos/{key}/from_timestamp": offset,
                               f"videos/{key}/to_timestamp": offset + len(f) / meta.fps})
                    offset += len(f) / meta.fps
            else:
                for e, f in enumerate(frames):
                    encode(out / f"videos/chunk-{e // CHUNK:03d}/{key}/episode_{e:06d}.mp4", f, meta.fps, codec)
    tasks = list(meta.instructions)
    if v3:
        _write_parquet(out / "data/chunk-000/file-000.parquet", rows)
        _write_parquet(out / "meta/tasks.parquet", {"task_index": list(range(len(tasks))), "task": tasks}, index="task")
        for ep in eps:
            ep.update({"data/chunk_index": 0, "data/file_index": 0})
        _write_parquet(out / "meta/episodes/chunk-000/file-000.parquet", {k: [ep[k] for ep in eps] for k in eps[0]})
        data_path = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        video_path = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    else:
        for name, lines in (("tasks.jsonl", [{"task_index": i, "task": t} for i, t in enumerate(tasks)]),
                            ("episodes.jsonl", [{k: ep[k] for k in ("episode_index", "tasks", "length")}
                                                for ep in eps])):
            text = "".join(json.dumps(r) + "\n" for r in lines)
            atomic_save(out / "meta" / name, lambda tmp, text=text: Path(tmp).write_text(text))
        data_path = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        video_path = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    atomic_write_json(out / "meta" / "info.json", {
        "codebase_version": version, "robot_type": meta.backend, "total_episodes": len(eps), "total_frames": start,
        "total_tasks": len(tasks), "chunks_size": CHUNK, "fps": meta.fps, "splits": {"train": f"0:{len(eps)}"},
        "data_path": data_path, "video_path": video_path if video else None,
        "features": _features(meta.image_size, video, meta.fps, codec)})
    return out
