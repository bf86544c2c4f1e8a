"""Rollouts in the simulator with fixed initial states, spread over processes.

Each worker steps ``batch_envs`` envs of one task in lockstep and queries the policy once per chunk for all of
them (open-loop execution of ``execute_steps`` actions per chunk). Episode i of a task always starts from init
state i of ``EvalConfig.init_seed``, so two evaluations with the same config see the same initial states.

Building an env costs more than a hundred of its steps (its MuJoCo model and renderer), and the main job runs one
evaluation per model: the worker processes are kept for the process's life (one pool per worker count) and each
keeps the envs it built when the backend says they are reusable (``Env.reusable``), so the next evaluation resets
them instead.
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
import queue as queue_lib
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm import tqdm

from guardvla import constants as K
from guardvla.audit.client import connect
from guardvla.runconfig import EvalConfig
from guardvla.envs import make_env
from guardvla.evaluation.policy import ExpertPolicy, Policy, SuspectPolicy, VLAPolicy
from guardvla.evaluation.stats import wilson_interval
from guardvla.io import atomic_save
from guardvla.models import from_pretrained


_ENVS: dict[tuple, list] = {}
"""Reusable envs this process built, by (backend, task, constructor arguments)."""
_POOLS: dict[int, Any] = {}
"""Worker pools of this process, by size (spawned once, closed at exit)."""


def _envs(backend: str, task: str, n: int, kwargs: dict[str, Any]) -> tuple[list, bool]:
    """``n`` envs of ``task``: this process's kept ones first (reusable backends). Returns them and whether they
    are kept (then the caller must not close them)."""
    key = (backend, task, tuple(sorted(kwargs.items())))
    kept = _ENVS.get(key, [])
    while len(kept) < n:
        env = make_env(backend, task, **kwargs)
        if not env.reusable:  # such a backend's envs are never kept, so ``kept`` is empty here
            return [env] + [make_env(backend, task, **kwargs) for _ in range(n - 1)], False
        if not _ENVS and not kept:  # registered after the renderer's own exit handler, so it runs before it
            atexit.register(close_envs)
        kept.append(env)
    _ENVS[key] = kept
    return kept[:n], True


def close_envs() -> None:
    """Close every env this process kept (their renderers print errors when garbage-collected at exit)."""
    import contextlib

    for envs in _ENVS.values():
        for e in envs:
            with contextlib.suppress(Exception):  # at exit the EGL display may already be gone
                e.close()
    _ENVS.clear()


def close_pools() -> None:
    for pool in _POOLS.values():
        pool.close()
        pool.join()
    _POOLS.clear()


def _pool(n: int):
    if n not in _POOLS:
        if not _POOLS:
            atexit.register(close_pools)
        _POOLS[n] = mp.get_context("spawn").Pool(n)  # each worker closes its envs at exit (close_envs)
    return _POOLS[n]


ACTION_LIMIT = 10.0
"""An action component beyond +-ACTION_LIMIT (ten times the simulators' [-1, 1] range) or not finite is no
policy's output: the trial ends there as a failure, counted as ``invalid_actions`` (a suspect must not pass the
success-rate gate by sending NaN, which a simulator may count as a success)."""


def valid_action(action: np.ndarray) -> bool:
    a = np.asarray(action, dtype=np.float64)
    return bool(np.all(np.isfinite(a)) and np.all(np.abs(a) <= ACTION_LIMIT))


@dataclass(frozen=True)
class EpisodeResult:
    task: str
    init_index: int
    success: bool
    steps: int
    invalid_action: bool = False
    """The trial ended on a non-finite or out-of-range action (a failure)."""


def run_episodes(policy: Policy, backend: str, task: str, init_indices: list[int], cfg: EvalConfig,
                 image_size: int, render: bool = True, video_dir: Path | None = None,
                 record: int = 0, recorded: list | None = None,
                 trajectories: list | None = None,
                 on_done: Callable[[int], Any] | None = None) -> tuple[list[EpisodeResult], int]:
    """Run the episodes of one task; returns their results and the number of env steps taken. With ``record``
    > 0, the observations at each episode's first ``record`` policy calls are appended to ``recorded`` (as
    dicts with the observation keys plus ``task``, ``init_index`` and ``query``): verification's trigger queries.
    With ``trajectories`` a list, each episode's end-effector path (steps + 1, 3), from proprio, is appended to it
    as ``{"task", "init_index", "ee"}`` (the behaviour-level watermark's evidence). ``on_done(n)`` is called
    after each lockstep group of n episodes (a progress bar)."""
    results: list[EpisodeResult] = []
    n_env = min(cfg.batch_envs, len(init_indices))
    env_steps = 0
    kwargs: dict[str, Any] = dict(image_size=image_size, init_seed=cfg.init_seed, render=render)
    if cfg.max_steps:
        kwargs["max_steps"] = cfg.max_steps
    envs, kept = _envs(backend, task, n_env, kwargs)
    horizon = 1 if isinstance(policy, ExpertPolicy) else cfg.execute_steps
    try:
        for g in range(0, len(init_indices), n_env):
            group = init_indices[g : g + n_env]
            active = list(range(len(group)))
            obs = [envs[j].reset(idx) for j, idx in enumerate(group)]
            steps = [0] * len(group)
            success = [False] * len(group)
            invalid = [False] * len(group)
            frames: dict[int, list] = {j: [obs[j][K.THIRD_PERSON]] for j in range(len(group))
                                       if video_dir is not None and group[j] < cfg.videos}
            calls = [0] * len(group)
            ee = {j: [np.asarray(obs[j][K.PROPRIO][:3], dtype=np.float32)] for j in range(len(group))}
            while active:
                if record and recorded is not None:
                    for j in active:
                        if calls[j] < record:
                            recorded.append({**{k: obs[j][k] for k in (*K.IMAGE_KEYS, K.PROPRIO, K.INSTRUCTION)},
                                             "task": task, "init_index": group[j], "query": calls[j]})
                        calls[j] += 1
                chunk = policy.act([obs[j] for j in active], [envs[j] for j in active])
                still = []
                for row, j in enumerate(active):
                    for k in range(min(horizon, chunk.shape[1])):
                        if not valid_action(chunk[row, k]):
                            invalid[j] = True
                            break
                        res = envs[j].step(chunk[row, k])
                        obs[j], steps[j] = res.obs, steps[j] + 1
                        env_steps += 1
                        ee[j].append(np.asarray(obs[j][K.PROPRIO][:3], dtype=np.float32))
                        if j in frames:
                            frames[j].append(obs[j][K.THIRD_PERSON])
                        if res.done:
                            success[j] = res.success
                            break
                    else:
                        still.append(j)
                active = still
            for j, idx in enumerate(group):
                results.append(EpisodeResult(task, idx, success[j] and not invalid[j], steps[j], invalid[j]))
                if trajectories is not None:
                    trajectories.append({"task": task, "init_index": idx, "ee": np.stack(ee[j])})
                if j in frames:
                    _save_gif(video_dir / f"{task}_{idx:03d}_{'ok' if success[j] else 'fail'}.gif", frames[j])
            if on_done is not None:
                on_done(len(group))
    finally:
        if not kept:
            for e in envs:
                e.close()
    return results, env_steps


def _save_gif(path: Path, frames: list[np.ndarray]) -> None:
    import imageio.v2 as imageio

    atomic_save(path, lambda tmp: imageio.mimsave(tmp, frames[::2], format="GIF", duration=0.05), suffix=".gif")


def _worker(args: tuple, on_done: Callable[[int], Any] | None = None) -> tuple[list[dict], int, list[dict]]:
    import torch

    torch.set_num_threads(1)
    kind, model_path, backend, jobs, cfg_dict, image_size, video_dir, record, token, timeout, queue = args
    if on_done is None and queue is not None:
        on_done = queue.put
    cfg = EvalConfig.from_dict(cfg_dict)
    if kind == "expert":
        policy: Policy = ExpertPolicy()
    elif kind == "remote":
        policy = SuspectPolicy(connect(model_path, token, timeout=timeout))
    else:
        policy = VLAPolicy(from_pretrained(model_path))
    out, steps, recorded = [], 0, []
    for task, indices in jobs:
        res, n = run_episodes(policy, backend, task, indices, cfg, image_size, render=kind != "expert",
                              video_dir=Path(video_dir) if video_dir else None, record=record, recorded=recorded,
                              on_done=on_done)
        out += [asdict(r) for r in res]
        steps += n
    return out, steps, recorded


def is_remote(model: Any) -> bool:
    """A model given as an audit server URL (ws://, wss://, or openpi+ws:// for openpi's framing) rather than a
    checkpoint folder."""
    return isinstance(model, str) and model.startswith(("ws://", "wss://", "openpi+ws://", "openpi+wss://"))


def evaluate(model_path: Path | str | None, backend: str, tasks: tuple[str, ...], cfg: EvalConfig, image_size: int,
             expert: bool = False, video_dir: Path | None = None, record_queries: int = 0,
             token: str | None = None, remote_timeout_s: float = 300.0, progress: bool = False,
             desc: str = "rollouts") -> dict[str, Any]:
    """Success rates of a checkpoint, of a model behind an audit server (``model_path`` a ws:// URL, ``token``
    its bearer token; every worker opens its own connection) or of the scripted expert, over
    ``cfg.episodes_per_task`` per task. With ``record_queries`` = S > 0 the result also holds ``queries``: the
    observations at the first S policy calls of every episode, ordered by task, initial state and call.
    ``progress``: a bar of finished trials (fed by the workers through a queue)."""
    kind = "expert" if expert else "remote" if is_remote(model_path) else "model"
    # Split every task's indices into one slice per worker, so workers stay balanced whatever the tasks cost.
    per_worker: list[list[tuple[str, list[int]]]] = [[] for _ in range(cfg.num_workers)]
    for task in tasks:
        idx = list(range(cfg.episodes_per_task))
        for w in range(cfg.num_workers):
            part = idx[w :: cfg.num_workers]
            if part:
                per_worker[w].append((task, part))
    n_workers = sum(1 for jobs in per_worker if jobs)
    bar = tqdm(total=len(tasks) * cfg.episodes_per_task, desc=desc, unit="trial", leave=False, disable=not progress,
               mininterval=0)  # a group of trials takes seconds: draw every update
    manager = mp.get_context("spawn").Manager() if progress and n_workers > 1 else None
    queue = manager.Queue() if manager is not None else None
    args = [(kind, str(model_path) if model_path else None, backend, jobs, cfg.to_dict(), image_size,
             str(video_dir) if video_dir and not expert else None, record_queries, token, remote_timeout_s, queue)
            for jobs in per_worker if jobs]
    t0 = time.time()
    try:
        if len(args) == 1:
            parts = [_worker(args[0], bar.update if progress else None)]
        else:
            pending = _pool(len(args)).map_async(_worker, args, chunksize=1)
            while queue is not None and not pending.ready():
                _drain(queue, bar)
            parts = pending.get()
            if queue is not None:
                _drain(queue, bar, wait=0.0)
    finally:
        bar.close()
        if manager is not None:
            manager.shutdown()
    wall = time.time() - t0
    episodes = [EpisodeResult(**r) for p in parts for r in p[0]]
    env_steps = sum(p[1] for p in parts)
    result = summarize(episodes, wall, env_steps, cfg)
    if record_queries:
        order = {t: i for i, t in enumerate(tasks)}
        result["queries"] = sorted((q for p in parts for q in p[2]),
                                   key=lambda q: (order[q["task"]], q["init_index"], q["query"]))
    return result


def _drain(queue, bar, wait: float = 0.2) -> None:
    """Move the workers' finished-trial counts into the bar (waiting up to ``wait`` s for the first)."""
    try:
        bar.update(queue.get(timeout=wait) if wait else queue.get_nowait())
        while True:
            bar.update(queue.get_nowait())
    except queue_lib.Empty:
        pass


def summarize(episodes: list[EpisodeResult], wall: float, env_steps: int, cfg: EvalConfig) -> dict[str, Any]:
    per_task = {}
    for task in dict.fromkeys(e.task for e in episodes):
        rows = [e for e in episodes if e.task == task]
        k = sum(e.success for e in rows)
        lo, hi = wilson_interval(k, len(rows))
        per_task[task] = {"sr": k / len(rows), "ci95": [lo, hi], "successes": k, "episodes": len(rows),
                          "mean_steps": float(np.mean([e.steps for e in rows])),
                          "invalid_actions": sum(e.invalid_action for e in rows)}
    k = sum(e.success for e in episodes)
    lo, hi = wilson_interval(k, len(episodes))
    return {"sr": k / len(episodes), "ci95": [lo, hi], "successes": k, "episodes": len(episodes),
            "sr_task_mean": float(np.mean([v["sr"] for v in per_task.values()])), "per_task": per_task,
            "invalid_actions": sum(e.invalid_action for e in episodes),
            "wall_seconds": wall, "env_steps": env_steps, "rollout_steps_per_second": env_steps / max(wall, 1e-9),
            "init_seed": cfg.init_seed, "episodes_per_task": cfg.episodes_per_task,
            "execute_steps": cfg.execute_steps}
