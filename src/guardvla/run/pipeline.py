"""The benign pipeline of the embedded default: demos -> base model -> fine-tuned clean model -> rollouts.

Datasets and the base checkpoint are cached under ``cache_dir`` by a hash of the configs that made them, so
every later run (the three GuardVLA variants, attacks, baselines) reuses them; a changed config makes new ones.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from guardvla.config import GuardVLAError, config_hash
from guardvla.runconfig import DataConfig, EnvConfig, RunConfig
from guardvla.data.format import load_meta
from guardvla.data.generate import generate_dataset
from guardvla.envs import backend_instructions, data_version_tag
from guardvla.evaluation.rollout import evaluate
from guardvla.io import atomic_write_json
from guardvla.run.layout import RunLayout
from guardvla.run.presets import get_preset
from guardvla.training.trainer import TrainResult, train


def backend_corpus(backend: str) -> list[str]:
    """Every instruction the backend knows: the tokenizer is trained on it, so base and fine-tunes share it."""
    return backend_instructions(backend)


def dataset_dir(cfg: RunConfig, env: EnvConfig, data: DataConfig) -> Path:
    return Path(cfg.cache_dir) / "datasets" / f"{env.backend}{data_version_tag(env.backend)}-{config_hash(env, data)}"


def ensure_dataset(cfg: RunConfig, env: EnvConfig | None = None, data: DataConfig | None = None,
                   progress: bool = True) -> Path:
    """Generate (or finish) the demonstrations for ``env``/``data`` (default: the run's suite); with
    ``data.path`` set, that dataset, checked against ``env``."""
    env, data = env or cfg.env, data or cfg.data
    if data.path:
        return user_dataset(Path(data.path), env)
    root = dataset_dir(cfg, env, data)
    if not (root / "stats.json").is_file():
        generate_dataset(root, env.backend, env.tasks, data.episodes_per_task, env.image_size,
                         init_seed=data.init_seed, progress=progress)
        env.save(root / "env_config.json")
        data.save(root / "data_config.json")
    return root


def user_dataset(root: Path, env: EnvConfig) -> Path:
    """The user's dataset ``root`` (data.path), refused by name unless it is a finished dataset of ``env``'s
    backend, image size and tasks (the models evaluate in that env: its tasks must be the dataset's)."""
    meta = load_meta(root)
    if not (root / "stats.json").is_file():
        raise GuardVLAError(f"dataset {root} is unfinished (no stats.json): run its import again to finish it")
    if meta.backend != env.backend or meta.image_size != env.image_size:
        raise GuardVLAError(f"dataset {root} is {meta.backend} at {meta.image_size} px, the run's env is "
                            f"{env.backend} at {env.image_size} px (--set env.backend=... env.image_size=...)")
    if tuple(meta.tasks) != tuple(env.tasks):
        raise GuardVLAError(f"dataset {root} holds the tasks {', '.join(meta.tasks)}; the run's env.tasks are "
                            f"{', '.join(env.tasks)} (--set env.tasks={','.join(meta.tasks)})")
    return root


def base_env_data(cfg: RunConfig) -> tuple[EnvConfig, DataConfig]:
    """The base suite's env and data (never the user's dataset: data.path is the run's own suite)."""
    env = dataclasses.replace(cfg.env, tasks=cfg.base.tasks)
    data = dataclasses.replace(cfg.data, episodes_per_task=cfg.base.episodes_per_task, path="")
    return env, data


def base_name(cfg: RunConfig) -> str:
    env, data = base_env_data(cfg)
    return f"{cfg.model.family}{data_version_tag(env.backend)}-{config_hash(env, data, cfg.model, cfg.base.train)}"


def shipped_base(name: str) -> Path | None:
    """A base checkpoint that ships with the package (src/guardvla/assets/base/<name>), if there is one."""
    from importlib.resources import files

    p = Path(str(files("guardvla") / "assets" / "base" / name))
    return p if (p / "final" / "config.json").is_file() and (p / "result.json").is_file() else None


def ensure_base(cfg: RunConfig, progress: bool = True, use_shipped: bool = True) -> tuple[Path | None, dict[str, Any]]:
    """The base checkpoint for the run's configs: the shipped one when its config hash matches (unless
    ``use_shipped`` is False), else pretrained (or resumed, or reused) in the cache. Returns its path and a
    record of what it cost."""
    if not cfg.base.enabled:
        return None, {"enabled": False}
    env, data = base_env_data(cfg)
    name = base_name(cfg)
    out = Path(cfg.cache_dir) / "base" / name
    shipped = shipped_base(name) if use_shipped else None
    if shipped is not None and not (out / "result.json").is_file():
        r = json.loads((shipped / "result.json").read_text())
        return shipped / "final", {"enabled": True, "tasks": list(cfg.base.tasks), "checkpoint": str(shipped / "final"),
                                   "shipped": True, "train_minutes": r["minutes"], "steps": r["steps"]}
    t0 = time.time()
    root = ensure_dataset(cfg, env, data, progress)
    gen_minutes = (time.time() - t0) / 60
    res = train(cfg.base.train, cfg.model, root, out, seed=cfg.seed, corpus=backend_corpus(env.backend),
                progress=progress, desc="base")
    cfg.base.save(out / "base_config.json")
    return res.checkpoint, {"enabled": True, "tasks": list(cfg.base.tasks), "checkpoint": str(res.checkpoint),
                            "shipped": False, "train_minutes": res.minutes, "steps": res.steps, "demo_minutes_this_run": gen_minutes}


def task_name(cfg: RunConfig) -> str:
    return f"{cfg.model.family}-{config_hash(cfg.env, cfg.data, cfg.model, cfg.train)}-{base_name(cfg) if cfg.base.enabled else 'scratch'}"


def shipped_task_model(name: str) -> Path | None:
    """A task model that ships with the package (src/guardvla/assets/task/<name>), if there is one."""
    from importlib.resources import files

    p = Path(str(files("guardvla") / "assets" / "task" / name))
    return p if (p / "final" / "config.json").is_file() and (p / "result.json").is_file() else None


def shipped_task_checkpoint() -> Path:
    """The final folder of the first task model the package ships (a real checkpoint for tools and tests)."""
    from importlib.resources import files

    found = sorted(Path(str(files("guardvla") / "assets" / "task")).glob("*/final"))
    if not found:
        raise GuardVLAError("this install ships no task model (src/guardvla/assets/task is empty)")
    return found[0]


def ensure_task_model(cfg: RunConfig, progress: bool = True, use_shipped: bool = True) -> tuple[Path, dict[str, Any]]:
    """The suite's clean fine-tune of the base with the run's recipe (``guardvla benign`` trains the same model):
    the common starting point of the GuardVLA variants on the embedded default. Shipped for the default preset,
    else trained (or resumed, or reused) in the cache."""
    name = task_name(cfg)
    out = Path(cfg.cache_dir) / "task" / name
    shipped = shipped_task_model(name) if use_shipped else None
    if shipped is not None and not (out / "result.json").is_file():
        r = json.loads((shipped / "result.json").read_text())
        return shipped / "final", {"checkpoint": str(shipped / "final"), "shipped": True,
                                   "train_minutes": r["minutes"], "steps": r["steps"]}
    base, _ = ensure_base(cfg, progress)
    dataset = ensure_dataset(cfg, progress=progress)
    res = train(cfg.train, cfg.model, dataset, out, seed=cfg.seed, init_from=base,
                corpus=backend_corpus(cfg.env.backend), progress=progress, desc="task model")
    return res.checkpoint, {"checkpoint": str(res.checkpoint), "shipped": False, "train_minutes": res.minutes,
                            "steps": res.steps}


def run_dir(cfg: RunConfig) -> Path:
    return RunLayout.of(cfg).root


def finetune(cfg: RunConfig, name: str, init_from: Path | None, dataset: Path, progress: bool = True,
             **kwargs: Any) -> TrainResult:
    """One fine-tune of the run's recipe into <run>/<name>/ (the three GuardVLA variants all come through here)."""
    return train(cfg.train, cfg.model, dataset, RunLayout.of(cfg).variant(name), seed=cfg.seed, init_from=init_from,
                 corpus=backend_corpus(cfg.env.backend), progress=progress, desc=name, **kwargs)


def run_benign(cfg: RunConfig, progress: bool = True) -> dict[str, Any]:
    """Demos, base, clean fine-tune and evaluation (model and expert on the same initial states)."""

    out = run_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    cfg.save(out / "config.json")
    t0 = time.time()
    dataset = ensure_dataset(cfg, progress=progress)
    demo_minutes = (time.time() - t0) / 60
    base, base_record = ensure_base(cfg, progress)
    res = finetune(cfg, "clean", base, dataset, progress)
    ev = evaluate(res.checkpoint, cfg.env.backend, cfg.env.tasks, cfg.eval, cfg.env.image_size,
                  video_dir=out / "videos" if cfg.eval.videos else None, progress=progress)
    atomic_write_json(out / "eval_clean.json", ev)
    expert = None
    if cfg.eval.expert_reference:
        expert = evaluate(None, cfg.env.backend, cfg.env.tasks, cfg.eval, cfg.env.image_size, expert=True,
                          progress=progress, desc="expert rollouts")
        atomic_write_json(out / "eval_expert.json", expert)
    report = {
        "preset": cfg.name, "tasks": list(cfg.env.tasks), "rollouts_per_task": cfg.eval.episodes_per_task,
        "sr_clean": ev["sr"], "sr_clean_ci95": ev["ci95"], "sr_expert": expert["sr"] if expert else None,
        "per_task": {t: {"sr_clean": ev["per_task"][t]["sr"], "ci95": ev["per_task"][t]["ci95"],
                         "sr_expert": expert["per_task"][t]["sr"] if expert else None} for t in cfg.env.tasks},
        "train_minutes": res.minutes, "train_steps": res.steps, "train_steps_per_second": res.steps_per_second,
        "rollout_steps_per_second": ev["rollout_steps_per_second"], "eval_minutes": ev["wall_seconds"] / 60,
        "demo_minutes_this_run": demo_minutes, "base": base_record, "checkpoint": str(res.checkpoint),
        "dataset": str(dataset),
    }
    atomic_write_json(out / "benign.json", report)
    return report


def resolve_init(cfg: RunConfig, progress: bool = True) -> tuple[Path | None, dict[str, Any]]:
    """The common starting checkpoint of every variant (``guard.init``)."""
    init = cfg.guard.init
    if init == "scratch":
        return None, {"init": "scratch"}
    if init == "base":
        path, rec = ensure_base(cfg, progress)
        return path, {"init": "base", **rec}
    if init == "task":
        path, rec = ensure_task_model(cfg, progress)
        return path, {"init": "task", **rec}
    if init == "shipped":
        name = task_name(get_preset("default"))
        found = shipped_task_model(name)
        if found is None:
            raise GuardVLAError(f"guard.init 'shipped': the package has no shipped task model {name}")
        return found / "final", {"init": "shipped", "task_model": name}
    p = Path(init)
    if not (p / "config.json").is_file():
        raise GuardVLAError(f"guard.init {init!r} is neither 'task', 'shipped', 'base', 'scratch' nor a checkpoint "
                            "folder")
    return p, {"init": str(p)}
