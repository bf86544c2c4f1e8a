"""Run-level config sections. A complete run is a :class:`RunConfig`; named ones live in ``guardvla.run.presets``."""

from __future__ import annotations

from dataclasses import dataclass, field

from guardvla.config import Config
from guardvla.runconfig.guard import GuardConfig
from guardvla.envs import BACKENDS, check_task
from guardvla.models.config import ModelConfig
from guardvla.training.config import TrainConfig

DEFAULT_SUITE = ("drawer-close", "button-press-topdown", "window-open", "door-open")
"""Embedded default: four image-solvable Meta-World tasks, from easy (drawer-close) to harder (door-open)."""
BASE_SUITE = ("drawer-open", "button-press", "window-close", "door-close", "handle-press", "faucet-open",
              "plate-slide", "coffee-button")
"""Pretraining suite of the base model: Meta-World tasks disjoint from the default suite."""


@dataclass(frozen=True)
class EnvConfig(Config):
    backend: str = "metaworld"
    """Simulator backend (guardvla.envs.BACKENDS)."""
    tasks: tuple[str, ...] = DEFAULT_SUITE
    image_size: int = 96
    """Rendered side of both views (the model resizes to its own image_size)."""

    def validate(self) -> None:
        self._check(self.backend in BACKENDS, "backend", f"must be one of {BACKENDS}")
        self._check(len(self.tasks) > 0, "tasks", "must name at least one task")
        self._check(len(set(self.tasks)) == len(self.tasks), "tasks", "must not repeat a task")
        if self.backend in BACKENDS:
            for t in self.tasks:
                check_task(self.backend, t)  # raises with a did-you-mean; needs no simulator
        self._check(32 <= self.image_size <= 512, "image_size", "must be in [32, 512]")


@dataclass(frozen=True)
class DataConfig(Config):
    episodes_per_task: int = 50
    """Successful expert demonstrations kept per task."""
    init_seed: int = 0
    """Seed of the fixed initial states the demos start from (evaluation uses EvalConfig.init_seed)."""
    path: str = ""
    """A dataset folder of the user's (``guardvla data-import``; ``--dataset``) that the run trains, co-trains and
    calibrates on instead of the generated demonstrations of its suite; its tasks must be the run's env.tasks."""

    def validate(self) -> None:
        self._check(self.episodes_per_task > 0, "episodes_per_task", "must be > 0")


@dataclass(frozen=True)
class BaseConfig(Config):
    """The base checkpoint the suite's models are fine-tuned from (pretrained on other tasks)."""

    enabled: bool = True
    tasks: tuple[str, ...] = BASE_SUITE
    episodes_per_task: int = 25
    train: TrainConfig = field(default_factory=lambda: TrainConfig(steps=4000))

    def validate(self) -> None:
        self._check(len(self.tasks) > 0, "tasks", "must name at least one task")
        self._check(self.episodes_per_task > 0, "episodes_per_task", "must be > 0")


@dataclass(frozen=True)
class EvalConfig(Config):
    episodes_per_task: int = 50
    init_seed: int = 1000
    """Seed of the evaluation's fixed initial states: disjoint from the demos' (DataConfig.init_seed)."""
    execute_steps: int = 8
    """Actions of each predicted chunk executed before the next query (open-loop chunking)."""
    batch_envs: int = 10
    """Envs stepped in lockstep per worker, sharing batched model calls."""
    num_workers: int = 2
    """Rollout processes."""
    expert_reference: bool = True
    """Also run the scripted expert on the same initial states (sr_expert)."""
    videos: int = 0
    """GIFs saved per task (third-person view)."""
    max_steps: int = 0
    """Override the task's step limit (0 = the task's own)."""

    def validate(self) -> None:
        for f in ("episodes_per_task", "execute_steps", "batch_envs", "num_workers"):
            self._check(getattr(self, f) > 0, f, "must be > 0")
        self._check(self.videos >= 0, "videos", "must be >= 0")
        self._check(self.max_steps >= 0, "max_steps", "must be >= 0")


@dataclass(frozen=True)
class RunConfig(Config):
    name: str = "default"
    seed: int = 0
    output_dir: str = "runs"
    """Runs write to <output_dir>/<name>/."""
    cache_dir: str = "cache"
    """Datasets and base checkpoints, keyed by a hash of the config that made them."""
    env: EnvConfig = field(default_factory=EnvConfig)
    data: DataConfig = field(default_factory=DataConfig)
    base: BaseConfig = field(default_factory=BaseConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    guard: GuardConfig = field(default_factory=GuardConfig)
    """The GuardVLA method: variants, co-training, calibration, verification."""

    def validate(self) -> None:
        self._check(bool(self.name) and "/" not in self.name, "name", "must be a non-empty folder name")
        overlap = set(self.base.tasks) & set(self.env.tasks)
        self._check(not (self.base.enabled and overlap), "base",
                    f"tasks must be disjoint from env.tasks (shared: {sorted(overlap)})")
