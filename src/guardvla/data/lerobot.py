"""Import a LeRobot-format data set (v2.x or v3.0; images or video) into the episode dataset format.

A LeRobot data set is a folder with ``meta/info.json`` (``codebase_version``, ``fps``, ``features``, the path
templates ``data_path`` and ``video_path``), the tasks (``meta/tasks.jsonl`` in v2.x, ``meta/tasks.parquet`` in
v3.0) and parquet files under ``data/`` (one per episode in v2.x, several episodes per file in v3.0), each row one
frame with ``episode_index``, ``frame_index``, ``timestamp`` and ``task_index``. An image view is either stored in
the parquet files (dtype ``image``: a struct of encoded ``bytes``) or in mp4 files (dtype ``video``): in v2.x one
file per episode and view (``video_path`` with ``episode_chunk``, ``video_key``, ``episode_index``), in v3.0
several episodes per file, each episode's offset in it (``videos/<key>/from_timestamp``) and its file
(``videos/<key>/chunk_index``, ``file_index``) in ``meta/episodes/``. Frames are taken at the episode's
timestamps (data/video.py decodes with PyAV).

Columns are found by their usual names (``image`` / ``observation.images.image`` for the third-person view,
``wrist_image`` / ``observation.images.wrist_image`` for the wrist, ``state`` / ``observation.state``, ``actions``
/ ``action``) or given explicitly. State and action of any width are mapped onto the format's 4-D proprio
(end-effector xyz, gripper opening) and 7-D action by a map (``--state-map``, ``--action-map``): one term per
output value, each a column index ``i``, a difference ``i-j`` or a constant ``=v``. Without a map, an 8-D state is
LIBERO's (eef position, axis-angle, two gripper joints: ``0,1,2,6-7``), a 4-D state and a 7-D action are taken
as they are, and any other width is refused with a message naming the map to give.

Task names come from ``task_names`` (instruction -> name; for LIBERO, the suite's ``spatial-0`` .. names, and for
any backend the env's own tasks matched by instruction, so that the imported data evaluate in that env) or are
``task-<index>``. Each episode is written atomically and skipped when already there, so an interrupted import
resumes.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.data import format as F
from guardvla.data.video import decode_all, frames_at
from guardvla.schema import EpisodeMeta, LeRobotInfo, check, load_json
from guardvla.envs import task_instruction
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
    info = load_json(p, str(p))
    check(LeRobotInfo, info, str(p))  # the fields import reads, each within its rule (guardvla/schema.py)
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


LIBERO_STATE_MAP = "0,1,2,6-7"
"""LIBERO's 8-D state onto the proprio: eef position and the gripper opening q0 - q1, as the LIBERO env reports it."""
MAP_FLAGS = {"state": "--state-map", K.ACTION: "--action-map"}
OUT_DIMS = {"state": K.PROPRIO_DIM, K.ACTION: K.ACTION_DIM}


def parse_map(spec: str, what: str) -> tuple[tuple, ...]:
    """``'0,1,2,6-7'`` -> one term per output value: ``('col', i)``, ``('diff', i, j)`` or ``('const', v)``."""
    terms = []
    for item in (t.strip() for t in spec.split(",")):
        try:
            if item.startswith("="):
                terms.append(("const", float(item[1:])))
            elif "-" in item[1:]:
                a, b = item.split("-", 1) if not item.startswith("-") else (None, None)
                terms.append(("diff", int(a), int(b)))
            else:
                terms.append(("col", int(item)))
            if any(isinstance(v, int) and v < 0 for v in terms[-1][1:]) or not np.isfinite(terms[-1][-1]):
                raise ValueError(item)
        except (TypeError, ValueError):
            raise GuardVLAError(f"{MAP_FLAGS[what]} {spec!r}: term {item!r} is not an index i >= 0, a difference "
                                "i-j or a finite constant =v") from None
    if len(terms) != OUT_DIMS[what]:
        raise GuardVLAError(f"{MAP_FLAGS[what]} {spec!r} has {len(terms)} terms; the {what} needs "
                            f"{OUT_DIMS[what]}")
    return tuple(terms)


def default_map(what: str, width: int, backend: str = "libero") -> str:
    """The map of a ``width``-wide state or action when none is given (an 8-D state is LIBERO's only for LIBERO
    data); other widths are refused by name."""
    if width == OUT_DIMS[what]:
        return ",".join(str(i) for i in range(width))
    if what == "state" and width == LIBERO_STATE_DIM and backend == "libero":
        return LIBERO_STATE_MAP
    want = ("4 terms: end-effector x, y, z and the gripper opening" if what == "state" else
            "7 terms: dx, dy, dz, droll, dpitch, dyaw, gripper")
    raise GuardVLAError(f"the data set's {what} is {width}-D; map it with {MAP_FLAGS[what]} ({want}; each a column "
                        "index i, a difference i-j or a constant =v)")


def apply_map(x: np.ndarray, terms: tuple[tuple, ...], what: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise GuardVLAError(f"the {what} column is not one vector per frame (shape {list(x.shape)})")
    used = [i for t in terms for i in t[1:] if t[0] != "const"]
    if used and max(used) >= x.shape[1]:
        raise GuardVLAError(f"{MAP_FLAGS[what]} uses column {max(used)}, the {what} has {x.shape[1]}")
    cols = [np.full(len(x), t[1], np.float32) if t[0] == "const" else x[:, t[1]] if t[0] == "col"
            else x[:, t[1]] - x[:, t[2]] for t in terms]
    return np.stack(cols, axis=1).astype(np.float32)


def proprio_from_state(state: np.ndarray, spec: str | None = None, backend: str = "libero") -> np.ndarray:
    s = np.asarray(state, dtype=np.float32)
    spec = spec or default_map("state", s.shape[1] if s.ndim == 2 else -1, backend)
    return apply_map(s, parse_map(spec, "state"), "state")


def _episodes(src: Path, columns: dict[str, str], extra: tuple[str, ...] = ()):
    """(episode_index, task_index, {column: list}) per episode, frames in frame_index order."""
    pq = _pyarrow()
    files = sorted((Path(src) / "data").rglob("*.parquet"))
    if not files:
        raise GuardVLAError(f"{src} has no parquet files under data/")
    wanted = list(dict.fromkeys([*columns.values(), *extra, "episode_index", "frame_index", "task_index"]))
    pending: dict[int, dict[str, list]] = {}
    for path in files:
        schema = pq.read_schema(path)
        missing = [c for c in wanted if c not in schema.names]
        if missing:
            raise GuardVLAError(f"{path} lacks columns {missing}")
        cols = pq.read_table(path, columns=wanted).to_pydict()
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


def read_episodes_meta(src: Path) -> dict[int, dict]:
    """v3.0: episode_index -> its row of meta/episodes/ (where each view's frames lie in which video file)."""
    files = sorted((Path(src) / "meta" / "episodes").rglob("*.parquet"))
    if not files:
        raise GuardVLAError(f"{src}: a v3.0 data set with video needs meta/episodes/*/*.parquet (missing)")
    out = {}
    for f in files:
        t = _pyarrow().read_table(f).to_pydict()
        for i, ep in enumerate(t["episode_index"]):
            out[int(ep)] = {k: v[i] for k, v in t.items()}
    return out


def episode_lengths(src: Path, info: dict) -> dict[int, int]:
    """episode_index -> its length as the metadata states it (v3.0 meta/episodes/, v2.x meta/episodes.jsonl);
    empty when the data set has no episode metadata."""
    src = Path(src)
    if str(info.get("codebase_version", "v2")).startswith("v3"):
        if not any((src / "meta" / "episodes").rglob("*.parquet")):
            return {}
        rows = read_episodes_meta(src).items()
    else:
        path = src / "meta" / "episodes.jsonl"
        if not path.is_file():
            return {}
        rows = []
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.strip():
                try:
                    r = json.loads(line)
                except ValueError:
                    raise GuardVLAError(f"{path}:{n} is not JSON") from None
                e = check(EpisodeMeta, r if isinstance(r, dict) else {}, f"{path}:{n}")
                rows.append((e.episode_index, r))
    out = {}
    for ep, r in rows:
        out[int(ep)] = check(EpisodeMeta, {"episode_index": int(ep), "length": r.get("length")},
                             f"{src}: episode {ep}'s metadata").length
    return out


class VideoFrames:
    """The frames of a video view, per episode: v2.x one file per episode, v3.0 episodes at offsets in shared
    files (each episode's window decoded on its own, after a seek: never a whole shared file in memory)."""

    def __init__(self, src: Path, info: dict):
        self.src, self.info, self.fps = Path(src), info, float(info.get("fps", 10))
        self.v3 = str(info.get("codebase_version", "v2")).startswith("v3")
        self.template = info.get("video_path")
        if not self.template:
            raise GuardVLAError(f"{src}/meta/info.json has video features but no 'video_path'")
        self.episodes = read_episodes_meta(src) if self.v3 else None

    def get(self, key: str, ep: int, timestamps) -> np.ndarray:
        ts = np.asarray(timestamps, dtype=np.float64)
        if self.v3:
            row = self.episodes.get(ep)
            if row is None or f"videos/{key}/from_timestamp" not in row:
                raise GuardVLAError(f"{self.src}: meta/episodes has no video entry of {key!r} for episode {ep}")
            rel = self.template.format(video_key=key, chunk_index=int(row[f"videos/{key}/chunk_index"]),
                                       file_index=int(row[f"videos/{key}/file_index"]))
            ts = ts + float(row[f"videos/{key}/from_timestamp"])
        else:
            rel = self.template.format(episode_chunk=ep // int(self.info.get("chunks_size", 1000)), video_key=key,
                                       episode_index=ep)
        half = 0.5 / self.fps  # the episode's window of the file, with the lookup's tolerance
        times, frames = decode_all(self.src / rel, float(ts.min()) - half, float(ts.max()) + half)
        return frames_at(times, frames, ts, self.fps, f"{rel} (episode {ep})")


def env_task_names(backend: str, tasks) -> Callable[[str], str]:
    """instruction -> the name of the one of ``tasks`` (of the env ``backend``) with that instruction."""
    lookup = {_norm(task_instruction(backend, t)): t for t in tasks}

    def name_of(s: str) -> str:
        if _norm(s) not in lookup:
            raise GuardVLAError(f"instruction {s!r} is not that of any of the tasks {', '.join(tasks)} ({backend})")
        return lookup[_norm(s)]
    return name_of


def import_lerobot(src: str | Path, out: str | Path, image_size: int = 224, backend: str = "libero",
                   task_names: Callable[[str], str] | Mapping[str, str] | None = None,
                   columns: Mapping[str, str] | None = None, rotate180: bool = False,
                   max_episodes: int | None = None, state_map: str | None = None,
                   action_map: str | None = None, task_order: Sequence[str] = ()) -> Path:
    """Convert ``src`` (a LeRobot data set) into the dataset folder ``out``; returns ``out``. Task ids follow
    ``task_order`` (e.g. the env's tasks, so that the dataset is that run's), then the names' order."""
    src, out = Path(src), Path(out)
    info = read_info(src)
    cols = resolve_columns(info, columns)
    video = {f: cols[f] for f in (K.THIRD_PERSON, K.WRIST) if info["features"][cols[f]].get("dtype") == "video"}
    frames = VideoFrames(src, info) if video else None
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
    rank = {t: k for k, t in enumerate(task_order)}
    order = sorted(names, key=lambda i: (rank.get(names[i], len(rank)), names[i]))
    ids = {ti: k for k, ti in enumerate(order)}
    meta = F.DatasetMeta(backend=backend, fps=int(info.get("fps", 10)), image_size=image_size,
                         tasks=tuple(names[i] for i in order), instructions=tuple(instructions[i] for i in order))
    out.mkdir(parents=True, exist_ok=True)
    if (out / F.META).is_file() and F.load_meta(out) != meta:
        raise GuardVLAError(f"{out} already holds a different dataset; choose another --out")
    F.save_meta(out, meta)
    per_task: dict[int, int] = {}
    written = 0
    in_parquet = {f: c for f, c in cols.items() if f not in video}
    lengths = episode_lengths(src, info)
    for ep, ti, rows in _episodes(src, in_parquet, ("timestamp",) if video else ()):
        n = len(rows["frame_index"])
        if ep in lengths and lengths[ep] != n:
            raise GuardVLAError(f"episode {ep} has {n} rows under data/, but its metadata says {lengths[ep]} frames")
        if sorted(int(i) for i in rows["frame_index"]) != list(range(n)):
            raise GuardVLAError(f"episode {ep}'s frame_index is not 0..{n - 1} (frames missing or repeated)")
        if ti not in names:
            raise GuardVLAError(f"episode {ep} has task_index {ti}, which the tasks file does not list")
        index = per_task.get(ti, 0)
        per_task[ti] = index + 1
        path = F.episode_path(out, names[ti], index)
        if not path.is_file():
            actions = np.asarray(rows[cols[K.ACTION]], dtype=np.float32)
            actions = apply_map(actions, parse_map(action_map or default_map(
                K.ACTION, actions.shape[1] if actions.ndim == 2 else -1), K.ACTION), K.ACTION)
            views = {f: frames.get(cols[f], ep, rows["timestamp"]) if f in video else rows[cols[f]]
                     for f in (K.THIRD_PERSON, K.WRIST)}
            F.write_episode(path, {
                **{f: np.stack([_decode(c, image_size, rotate180) for c in v]) for f, v in views.items()},
                K.PROPRIO: proprio_from_state(np.asarray(rows[cols["state"]], dtype=np.float32), state_map, backend),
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
