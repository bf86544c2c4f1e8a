"""Import a LeRobot-format data set (for LIBERO: the parquet releases) into the episode dataset format.

A LeRobot data set is a folder with ``meta/info.json`` (``codebase_version``, ``fps``, ``features``), the tasks
(``meta/tasks.jsonl`` in v2.x, ``meta/tasks.parquet`` in v3.0) and parquet files under ``data/`` (one per episode
in v2.x, several episodes per file in v3.0), each row one frame with ``episode_index``, ``frame_index`` and
``task_index``. Images must be stored in the parquet files (features of dtype ``image``: a struct of encoded
``bytes``); video-encoded releases are refused with a message saying so.

Columns are found by their usual names (``image`` / ``observation.images.image`` for the third-person view,
``wrist_image`` / ``observation.images.wrist_image`` for the wrist, ``state`` / ``observation.state``, ``actions``
/ ``action``) or given explicitly. The LIBERO 8-D state (end-effector position, axis-angle, two gripper joints)
becomes the 4-D proprio of the format (position and the gripper opening q0 - q1, as the LIBERO env reports it).
Task names come from ``task_names`` (instruction -> name; for LIBERO, the suite's ``spatial-0`` .. names, so
that the imported data evaluate in the LIBERO env) or are ``task-<index>``. Each episode is written atomically
and skipped when already there, so an interrupted import resumes.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.data import format as F
from guardvla.envs.libero.tasks import instruction_for, suite_tasks

COLUMNS = {  # format field -> candidate LeRobot feature names, first found wins
    K.THIRD_PERSON: ("image", "observation.images.image", "observation.images.agentview", "observation.images.front"),
    K.WRIST: ("wrist_image", "observation.images.wrist_image", "observation.images.wrist"),
    "state": ("state", "observation.state"),
    K.ACTION: ("actions", "action"),
}
LIBERO_STATE_DIM = 8


def _pyarrow():
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise GuardVLAError("importing LeRobot data needs pyarrow: pip install 'guardvla[lerobot]'") from None
    return pq


def read_info(src: Path) -> dict:
    p = Path(src) / "meta" / "info.json"
    if not p.is_file():
        raise GuardVLAError(f"{src} is not a LeRobot data set (missing meta/info.json)")
    info = json.loads(p.read_text())
    if "features" not in info:
        raise GuardVLAError(f"{p} has no 'features'")
    return info


def read_tasks(src: Path) -> dict[int, str]:
    """task_index -> instruction, from meta/tasks.jsonl (v2.x) or meta/tasks.parquet (v3.0)."""
    meta = Path(src) / "meta"
    if (meta / "tasks.jsonl").is_file():
        rows = [json.loads(line) for line in (meta / "tasks.jsonl").read_text().splitlines() if line.strip()]
        return {int(r["task_index"]): str(r["task"]) for r in rows}
    if (meta / "tasks.parquet").is_file():
        t = _pyarrow().read_table(meta / "tasks.parquet").to_pydict()
        names = t.get("task") or t.get("__index_level_0__")
        if names is None:
            raise GuardVLAError(f"{meta / 'tasks.parquet'} has neither a 'task' column nor an index of tasks")
        return {int(i): str(n) for i, n in zip(t["task_index"], names)}
    raise GuardVLAError(f"{src} has no meta/tasks.jsonl or meta/tasks.parquet")


def resolve_columns(info: dict, overrides: Mapping[str, str] | None = None) -> dict[str, str]:
    features = info["features"]
    out = {}
    for field, candidates in COLUMNS.items():
        name = (overrides or {}).get(field) or next((c for c in candidates if c in features), None)
        if name is None or name not in features:
            raise GuardVLAError(f"no column for {field!r} in the data set (features: {', '.join(features)}); "
                                f"name it with --map {field}=COLUMN")
        if field in (K.THIRD_PERSON, K.WRIST) and features[name].get("dtype") == "video":
            raise GuardVLAError(f"column {name!r} is video-encoded; only data sets with images stored in the "
                                "parquet files (dtype 'image', e.g. the LIBERO parquet release) can be imported")
        out[field] = name
    return out


def _decode(cell, size: int, rotate180: bool) -> np.ndarray:
    from PIL import Image

    if isinstance(cell, dict):
        if cell.get("bytes") is None:
            raise GuardVLAError(f"an image cell has no bytes (path {cell.get('path')!r}): images must be embedded")
        img = Image.open(io.BytesIO(cell["bytes"])).convert("RGB")
    else:
        img = Image.fromarray(np.asarray(cell, dtype=np.uint8)).convert("RGB")
    if img.size != (size, size):
        img = img.resize((size, size), Image.BILINEAR)
    a = np.asarray(img, dtype=np.uint8)
    return a[::-1, ::-1].copy() if rotate180 else a


def proprio_from_state(state: np.ndarray) -> np.ndarray:
    s = np.asarray(state, dtype=np.float32)
    if s.ndim != 2 or s.shape[1] != LIBERO_STATE_DIM:
        raise GuardVLAError(f"expected the LIBERO {LIBERO_STATE_DIM}-D state (eef position, axis-angle, two gripper "
                            f"joints), got shape {s.shape[1:]}")
    return np.concatenate([s[:, :3], s[:, 6:7] - s[:, 7:8]], axis=1)


def _episodes(src: Path, columns: dict[str, str]):
    """(episode_index, task_index, {column: list}) per episode, frames in frame_index order."""
    pq = _pyarrow()
    files = sorted((Path(src) / "data").rglob("*.parquet"))
    if not files:
        raise GuardVLAError(f"{src} has no parquet files under data/")
    wanted = list(dict.fromkeys([*columns.values(), "episode_index", "frame_index", "task_index"]))
    pending: dict[int, dict[str, list]] = {}
    for path in files:
        table = pq.read_table(path)
        missing = [c for c in wanted if c not in table.column_names]
        if missing:
            raise GuardVLAError(f"{path} lacks columns {missing}")
        cols = table.select(wanted).to_pydict()
        for i, ep in enumerate(cols["episode_index"]):
            rows = pending.setdefault(int(ep), {c: [] for c in wanted})
            for c in wanted:
                rows[c].append(cols[c][i])
    for ep in sorted(pending):
        rows = pending[ep]
        order = np.argsort(rows["frame_index"], kind="stable")
        tasks = set(rows["task_index"])
        if len(tasks) != 1:
            raise GuardVLAError(f"episode {ep} has several task indices {sorted(tasks)}")
        yield ep, int(tasks.pop()), {c: [rows[c][j] for j in order] for c in wanted}


def import_lerobot(src: str | Path, out: str | Path, image_size: int = 224, backend: str = "libero",
                   task_names: Callable[[str], str] | Mapping[str, str] | None = None,
                   columns: Mapping[str, str] | None = None, rotate180: bool = False,
                   max_episodes: int | None = None) -> Path:
    """Convert ``src`` (a LeRobot data set) into the dataset folder ``out``; returns ``out``."""
    src, out = Path(src), Path(out)
    info = read_info(src)
    cols = resolve_columns(info, columns)
    instructions = read_tasks(src)
    if callable(task_names):
        name_of = task_names
    elif task_names is not None:
        lookup = {_norm(k): v for k, v in task_names.items()}

        def name_of(s: str) -> str:
            if _norm(s) not in lookup:
                raise GuardVLAError(f"instruction {s!r} is not one of the given tasks")
            return lookup[_norm(s)]
    else:
        name_of = None
    names = {i: name_of(s) if name_of else f"task-{i}" for i, s in sorted(instructions.items())}
    if len(set(names.values())) != len(names):
        raise GuardVLAError(f"two task indices map to the same task name: {names}")
    order = sorted(names, key=lambda i: names[i])
    ids = {ti: k for k, ti in enumerate(order)}
    meta = F.DatasetMeta(backend=backend, fps=int(info.get("fps", 10)), image_size=image_size,
                         tasks=tuple(names[i] for i in order), instructions=tuple(instructions[i] for i in order))
    out.mkdir(parents=True, exist_ok=True)
    if (out / F.META).is_file() and F.load_meta(out) != meta:
        raise GuardVLAError(f"{out} already holds a different dataset; choose another --out")
    F.save_meta(out, meta)
    per_task: dict[int, int] = {}
    written = 0
    for ep, ti, rows in _episodes(src, cols):
        if ti not in names:
            raise GuardVLAError(f"episode {ep} has task_index {ti}, which the tasks file does not list")
        index = per_task.get(ti, 0)
        per_task[ti] = index + 1
        path = F.episode_path(out, names[ti], index)
        if not path.is_file():
            actions = np.asarray(rows[cols[K.ACTION]], dtype=np.float32)
            if actions.ndim != 2 or actions.shape[1] != K.ACTION_DIM:
                raise GuardVLAError(f"episode {ep}: expected {K.ACTION_DIM}-D actions in {cols[K.ACTION]!r}, got "
                                    f"shape {actions.shape[1:]}")
            F.write_episode(path, {
                K.THIRD_PERSON: np.stack([_decode(c, image_size, rotate180) for c in rows[cols[K.THIRD_PERSON]]]),
                K.WRIST: np.stack([_decode(c, image_size, rotate180) for c in rows[cols[K.WRIST]]]),
                K.PROPRIO: proprio_from_state(np.asarray(rows[cols["state"]], dtype=np.float32)),
                K.ACTION: actions,
                K.TASK_ID: ids[ti], "init_index": index, K.INSTRUCTION: instructions[ti]})
        written += 1
        if max_episodes is not None and written >= max_episodes:
            break
    F.compute_stats(out)
    return out


def _norm(s: str) -> str:
    return " ".join(s.lower().replace("_", " ").split())


def libero_task_names(suite: str) -> Callable[[str], str]:
    """instruction -> ``<suite>-<i>`` through the LIBERO package (the libero extra)."""

    lookup = {_norm(instruction_for(t)): t for t in suite_tasks(suite)}

    def name_of(s: str) -> str:
        if _norm(s) not in lookup:
            raise GuardVLAError(f"instruction {s!r} is not a task of LIBERO-{suite}")
        return lookup[_norm(s)]
    return name_of
