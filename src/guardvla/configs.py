"""Run-level config sections. A complete run is a :class:`RunConfig`; named ones live in ``guardvla.presets``."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

from guardvla.config import Config
from guardvla.guard.config import GuardConfig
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
        from guardvla.envs import BACKENDS

        self._check(self.backend in BACKENDS, "backend", f"must be one of {BACKENDS}")
        self._check(len(self.tasks) > 0, "tasks", "must name at least one task")
        self._check(len(set(self.tasks)) == len(self.tasks), "tasks", "must not repeat a task")
        if self.backend == "metaworld":
            from guardvla.envs.metaworld.tasks import spec

            for t in self.tasks:
                spec(t)  # raises with a did-you-mean
        if self.backend == "libero":
            from guardvla.envs.libero.tasks import parse_task

            for t in self.tasks:
                parse_task(t)  # needs no simulator
        self._check(32 <= self.image_size <= 512, "image_size", "must be in [32, 512]")


@dataclass(frozen=True)
class DataConfig(Config):
    episodes_per_task: int = 50
    """Successful expert demonstrations kept per task."""
    init_seed: int = 0
    """Seed of the fixed initial states the demos start from (evaluation uses EvalConfig.init_seed)."""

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


HASH_NEUTRAL = {"TrainConfig": {"snapshot_every": 0, "ema_decay": 0.0, "gradient_checkpointing": False,
                                "normalizer": "data"},
                "ImprintConfig": {"key": ""}, "VerifyConfig": {"alpha": 1e-6, "evidence_frames": 50,
                                                                          "remote_timeout_s": 300.0},
                "ModelConfig": {"views": 2, "flow_steps": 10, "expert_layers": 2, "expert_width": 0, "num_kv_heads": 0}}
"""Fields added after cache names (and the shipped base and task models' names) were fixed, which do not change
what is computed: left out of the hash at their default, so that those names stay the same."""


HASH_FIXED = {"TrainConfig": {"precision": "bf16"}, "CotrainConfig": {"precision": "bf16"},
              "BehaviorConfig": {"precision": "bf16"}}
"""Fields hashed as one fixed value whatever they are set to: precision ('auto', 'bf16' or 'fp32') changes the
arithmetic, not what is trained, and must never change a cache name (the shipped base and task models were
named when 'bf16' was the default)."""


def hash_view(x):
    if isinstance(x, dict):
        drop = HASH_NEUTRAL.get(x.get("_type"), {})
        fixed = HASH_FIXED.get(x.get("_type"), {})
        return {k: fixed.get(k, hash_view(v)) for k, v in x.items() if not (k in drop and v == drop[k])}
    if isinstance(x, list):
        return [hash_view(v) for v in x]
    return x


def config_hash(*parts: Config) -> str:
    """Short stable hash of configs: names cache entries so a changed config never reuses stale data."""
    blob = json.dumps([hash_view(p.to_dict()) for p in parts], sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:10]
