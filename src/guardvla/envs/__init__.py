"""Simulator backends behind one interface: one folder per backend (``<name>/env.py`` with its Env class as
``ENV``, ``<name>/tasks.py`` with ``check_task``, ``instruction_for`` and ``all_instructions``), found on disk and
imported when first used. Adding a backend means adding a folder."""

from __future__ import annotations

import importlib
from types import ModuleType

from guardvla.envs.base import Env, Observation, StepResult
from guardvla.plugins import check_name, plugin_folders

BACKENDS = tuple(plugin_folders(__file__, "env"))
DATA_VERSIONS = {"libero": 2}
"""Version of a backend's demonstrations where the code, not the config, changed them: part of the cache keys of
its datasets and base models, so that data made by older code is never reused (libero 2: sampled placements
from hard resets, guardvla/envs/libero/env.py). A backend not named here is at version 1, which the keys leave
out."""


def data_version_tag(backend: str) -> str:
    """``-v<N>`` for a backend in ``DATA_VERSIONS``, else empty: the cache-key part of its data's version."""
    v = DATA_VERSIONS.get(backend)
    return f"-v{v}" if v else ""


def _module(backend: str, part: str) -> ModuleType:
    check_name("env backend", backend, BACKENDS)
    return importlib.import_module(f"guardvla.envs.{backend}.{part}")


def make_env(backend: str, task: str, **kwargs) -> Env:
    """Build one env. ``backend`` is a name in BACKENDS; kwargs go to the backend's constructor."""
    return _module(backend, "env").ENV(task, **kwargs)


def check_task(backend: str, task: str) -> None:
    """Raise a one-line ConfigError (with a did-you-mean) unless ``task`` names a task of ``backend``; needs no
    simulator."""
    _module(backend, "tasks").check_task(task)


def task_instruction(backend: str, task: str) -> str:
    return _module(backend, "tasks").instruction_for(task)


def backend_instructions(backend: str) -> list[str]:
    """Every instruction the backend knows, sorted: the tokenizer's corpus, so base and fine-tunes share it."""
    return _module(backend, "tasks").all_instructions()


__all__ = ["Env", "Observation", "StepResult", "make_env", "check_task", "task_instruction", "backend_instructions",
           "BACKENDS", "DATA_VERSIONS", "data_version_tag"]
