"""Scripted-expert demonstrations into the episode dataset; resumable and atomic.

For each task, init indices 0, 1, 2, ... are tried in order; a successful expert episode is written as
``ep_<index>.npz``, a failed one is recorded in ``failed.json``. On restart, indices already written or failed
are skipped, so an interrupted generation resumes where it stopped and gives the same dataset.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.data import format as F
from guardvla.envs import make_env, task_instruction
from guardvla.io import atomic_write_json

FPS = {"metaworld": 80, "libero": 20}
"""Control rate per backend: Meta-World steps at 80 Hz (frame_skip 5 at 2.5 ms), LIBERO's controller at 20 Hz."""


def record_expert_episode(env, init_index: int) -> tuple[dict, bool]:
    """Run the scripted expert from one fixed initial state; returns the episode and whether it succeeded."""
    obs = env.reset(init_index)
    frames: dict[str, list] = {K.THIRD_PERSON: [], K.WRIST: [], K.PROPRIO: [], K.ACTION: []}
    success = False
    for _ in range(env.max_steps):
        action = env.expert_action()
        for key in (K.THIRD_PERSON, K.WRIST, K.PROPRIO):
            frames[key].append(obs[key])
        frames[K.ACTION].append(action)
        res = env.step(action)
        obs = res.obs
        if res.success:
            success = True
            break
    ep = {k: np.stack(v) for k, v in frames.items()}
    ep[K.INSTRUCTION] = env.instruction
    ep["init_index"] = init_index
    return ep, success


def generate_task(root: Path, backend: str, task: str, task_id: int, episodes_per_task: int, image_size: int,
                  init_seed: int = 0, max_attempts_factor: int = 3, progress: bool = True, position: int = 0) -> None:
    """Write (or finish) one task's episodes; tasks are independent, so they can run in parallel."""
    failed_path = root / F.EPISODES / task / "failed.json"
    failed = set(json.loads(failed_path.read_text())) if failed_path.is_file() else set()
    done = {int(p.stem.split("_")[1]) for p in F.list_episodes(root, task)}
    bar = tqdm(total=episodes_per_task, initial=min(len(done), episodes_per_task), desc=f"demos {task}",
               disable=not progress, leave=False, position=position)
    env = None
    try:
        index = 0
        while len(done) < episodes_per_task:
            if index >= episodes_per_task * max_attempts_factor:
                raise GuardVLAError(f"the {task} expert failed too often ({len(failed)} failures)")
            if index not in done and index not in failed:
                env = env or make_env(backend, task, image_size=image_size, init_seed=init_seed)
                ep, ok = record_expert_episode(env, index)
                if ok:
                    ep[K.TASK_ID] = task_id
                    F.write_episode(F.episode_path(root, task, index), ep)
                    done.add(index)
                    bar.update(1)
                else:
                    failed.add(index)
                    atomic_write_json(failed_path, sorted(failed))
            index += 1
    finally:
        bar.close()
        if env is not None:
            env.close()


def _task_worker(args: tuple) -> None:
    generate_task(*args)


def generate_dataset(
    root: Path,
    backend: str,
    tasks: tuple[str, ...],
    episodes_per_task: int,
    image_size: int,
    init_seed: int = 0,
    max_attempts_factor: int = 3,
    progress: bool = True,
    workers: int | None = None,
) -> Path:
    """Write (or finish) a dataset of ``episodes_per_task`` successful expert episodes per task, one task per
    worker process (``workers``: default one per CPU core, at most one per task). Every episode depends on its
    task and init index alone, so the dataset is the same whatever the number of workers."""
    root = Path(root)
    meta = F.DatasetMeta(backend, FPS[backend], image_size, tuple(tasks), tuple(task_instruction(backend, t) for t in tasks))
    if (root / F.META).is_file():
        old = F.load_meta(root)
        if (old.backend, old.tasks, old.image_size) != (meta.backend, meta.tasks, meta.image_size):
            raise GuardVLAError(
                f"dataset {root} exists with other settings (tasks {list(old.tasks)}, image size {old.image_size}); "
                "choose another output folder"
            )
    F.save_meta(root, meta)
    workers = max(1, min(len(tasks), workers or os.cpu_count() or 1))
    jobs = [(root, backend, task, task_id, episodes_per_task, image_size, init_seed, max_attempts_factor, progress,
             task_id % workers) for task_id, task in enumerate(tasks)]
    if workers == 1:
        for job in jobs:
            generate_task(*job)
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            pool.map(_task_worker, jobs, chunksize=1)
    F.compute_stats(root)
    return root
