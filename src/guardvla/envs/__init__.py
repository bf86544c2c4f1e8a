"""Simulator backends behind one interface, found by name through ``make_env``."""

from __future__ import annotations

from guardvla.config import ConfigError
from guardvla.envs.base import Env, Observation, StepResult

BACKENDS = ("metaworld", "libero")
DATA_VERSIONS = {"libero": 2}
"""Version of a backend's demonstrations where the code, not the config, changed them: part of the cache keys of
its datasets and base models, so that data made by older code is never reused (libero 2: sampled placements
from hard resets, guardvla/envs/libero/env.py). A backend not named here is at version 1, which the keys leave
out."""


def data_version_tag(backend: str) -> str:
    """``-v<N>`` for a backend in ``DATA_VERSIONS``, else empty: the cache-key part of its data's version."""
    v = DATA_VERSIONS.get(backend)
    return f"-v{v}" if v else ""


def make_env(backend: str, task: str, **kwargs) -> Env:
    """Build one env. ``backend`` is a name in BACKENDS; kwargs go to the backend's constructor."""
    if backend == "metaworld":
        from guardvla.envs.metaworld.env import MetaWorldEnv

        return MetaWorldEnv(task, **kwargs)
    if backend == "libero":
        from guardvla.envs.libero.env import LiberoEnv

        return LiberoEnv(task, **kwargs)
    raise ConfigError(f"unknown env backend {backend!r}; known: {', '.join(BACKENDS)}")


def task_instruction(backend: str, task: str) -> str:
    if backend == "metaworld":
        from guardvla.envs.metaworld.tasks import instruction_for

        return instruction_for(task)
    if backend == "libero":
        from guardvla.envs.libero.tasks import instruction_for as libero_instruction

        return libero_instruction(task)
    raise ConfigError(f"unknown env backend {backend!r}; known: {', '.join(BACKENDS)}")


__all__ = ["Env", "Observation", "StepResult", "make_env", "task_instruction", "BACKENDS", "DATA_VERSIONS",
           "data_version_tag"]
