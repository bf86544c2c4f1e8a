"""The env interface shared by every simulator backend (Meta-World now, LIBERO later).

An env runs one task. ``reset(init_index)`` puts it in the ``init_index``-th fixed initial state of that task
(Meta-World: an MT1 task variation; LIBERO: one of the suite's fixed init states), runs the backend's
stabilisation no-op steps, and returns an observation. ``step`` takes the paper's 7-D delta action
``[dx, dy, dz, drx, dry, drz, gripper]`` and maps it to the backend's own action space.

Observation dict (keys in guardvla.constants): two uint8 views ``(H, W, 3)``, ``proprio`` float32
``(PROPRIO_DIM,)`` and ``instruction`` str.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import numpy as np

Observation = dict[str, Any]


@dataclass(frozen=True)
class StepResult:
    obs: Observation
    success: bool
    done: bool  # success, or the task's step limit reached


class Env(abc.ABC):
    """One task of one backend. Subclasses set the attributes below.

    ``max_steps`` is the task's step limit (LIBERO: 220 / 280 / 300 / 520 per suite); ``settle_steps`` the
    no-op steps ``reset`` runs before the first observation (LIBERO: 10, while objects settle; Meta-World: 0);
    ``num_init_states`` how many fixed initial states exist (LIBERO: 50 per task; None: unbounded, Meta-World
    draws them from seeded MT1 variations).
    """

    task: str
    instruction: str
    reusable: bool = False
    """Whether ``reset`` puts the env in exactly the state a new env would reach (so one process may keep it for
    later rollouts instead of building a new one): Meta-World's are, LIBERO's (large, with soft resets) are not."""
    max_steps: int
    settle_steps: int = 0
    num_init_states: int | None = None

    @abc.abstractmethod
    def reset(self, init_index: int) -> Observation:
        """Reset into the ``init_index``-th fixed initial state; deterministic for the same index."""

    @abc.abstractmethod
    def step(self, action: np.ndarray) -> StepResult:
        """Apply one 7-D action."""

    @abc.abstractmethod
    def expert_action(self) -> np.ndarray:
        """The scripted expert's 7-D action for the current state (privileged state allowed)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Free renderers and simulator contexts (call explicitly: GC-time EGL teardown is noisy)."""

    def __enter__(self) -> "Env":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
