"""Meta-World MT1 env with two rendered views, a 4-D proprio state and the paper's 7-D action.

Action mapping (7-D GuardVLA -> 4-D Meta-World): ``[dx, dy, dz, drx, dry, drz, g] -> [dx, dy, dz, g]``. The Sawyer
end-effector keeps a fixed orientation in Meta-World, so the rotation deltas are dropped (experts' rotation
deltas are recorded as 0). Translation is in Meta-World's [-1, 1] units (1 = 1 cm of mocap motion per step);
gripper +1 closes, -1 opens, the LIBERO convention as well. Actions are clipped to [-1, 1].

Fixed initial states: MT1(task, seed=init_seed + i // 50).train_tasks[i % 50] is the i-th variation, so demos
(init_seed 0) and evaluation (init_seed 1000 by default) use disjoint object and goal positions.

Views: ``corner2`` (third-person; rendered upside down offscreen, flipped here) and ``gripperPOV`` (wrist),
rendered with the cheap settings (no multisampling, shadows or reflections).
Proprio: end-effector xyz and gripper opening, obs[:4]. Object and goal positions are *not* given.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from guardvla import constants as K
from guardvla.envs.base import Env, Observation, StepResult
from guardvla.envs.metaworld.tasks import spec

os.environ.setdefault("MUJOCO_GL", "egl")

VARIATIONS_PER_SEED = 50
THIRD_CAMERA = "corner2"
WRIST_CAMERA = "gripperPOV"


def to_metaworld_action(action: np.ndarray) -> np.ndarray:
    """7-D GuardVLA action -> 4-D Meta-World action (rotations dropped, clipped to [-1, 1])."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape[0] != K.ACTION_DIM:
        raise ValueError(f"expected a {K.ACTION_DIM}-D action, got shape {a.shape}")
    return np.clip(np.array([a[0], a[1], a[2], a[K.GRIPPER_INDEX]]), -1.0, 1.0)


def from_metaworld_action(action: np.ndarray) -> np.ndarray:
    """4-D Meta-World action -> 7-D GuardVLA action (zero rotation)."""
    a = np.clip(np.asarray(action, dtype=np.float32).reshape(-1), -1.0, 1.0)
    out = np.zeros(K.ACTION_DIM, dtype=np.float32)
    out[:3] = a[:3]
    out[K.GRIPPER_INDEX] = a[3]
    return out


class MetaWorldEnv(Env):
    reusable = True  # reset = set_task + a seeded reset of the MuJoCo data: nothing carries over
    _mt1_cache: dict[tuple[str, int], object] = {}
    """MT1 task sets by (env name, seed), shared by every env of the process: a task set is fixed data (its
    train_tasks), and building one takes most of an env's start-up (0.7 of 0.9 s)."""

    def __init__(self, task: str, image_size: int = 96, init_seed: int = 0, max_steps: int | None = None,
                 render: bool = True):
        import metaworld  # noqa: F401  (heavy import kept local)
        import mujoco
        from metaworld import policies

        self._spec = spec(task)
        self.task = task
        self.instruction = self._spec.instruction
        self.max_steps = int(max_steps or self._spec.max_steps)
        self.image_size = int(image_size)
        self.init_seed = int(init_seed)
        self.render = bool(render)  # False: observations carry no images (the expert reference needs none)
        self._name = f"{task}-v3"
        mt1 = self._mt1(self.init_seed)
        self._env = mt1.train_classes[self._name]()
        self._env.set_task(mt1.train_tasks[0])
        model = self._env.unwrapped.model
        model.vis.quality.offsamples = 0
        model.light_castshadow[:] = 0
        model.mat_reflectance[:] = 0
        self._renderer = mujoco.Renderer(model, self.image_size, self.image_size) if self.render else None
        self._expert = getattr(policies, self._spec.expert)()
        self._raw_obs: np.ndarray | None = None
        self._t = 0

    def _mt1(self, seed: int):
        import metaworld

        key = (self._name, seed)
        if key not in MetaWorldEnv._mt1_cache:
            MetaWorldEnv._mt1_cache[key] = metaworld.MT1(self._name, seed=seed)
        return MetaWorldEnv._mt1_cache[key]

    def _render(self) -> dict[str, np.ndarray]:
        data = self._env.unwrapped.data
        self._renderer.update_scene(data, camera=THIRD_CAMERA)
        third = np.ascontiguousarray(self._renderer.render()[::-1])
        self._renderer.update_scene(data, camera=WRIST_CAMERA)
        wrist = self._renderer.render().copy()
        return {K.THIRD_PERSON: third, K.WRIST: wrist}

    def _observe(self) -> Observation:
        obs: Observation = self._render() if self.render else {}
        obs[K.PROPRIO] = self._raw_obs[: K.PROPRIO_DIM].astype(np.float32)
        obs[K.INSTRUCTION] = self.instruction
        return obs

    def reset(self, init_index: int) -> Observation:
        if init_index < 0:
            raise ValueError(f"init_index must be >= 0 (got {init_index})")
        mt1 = self._mt1(self.init_seed + init_index // VARIATIONS_PER_SEED)
        self._env.set_task(mt1.train_tasks[init_index % VARIATIONS_PER_SEED])
        self._raw_obs, _ = self._env.reset(seed=self.init_seed + init_index)
        self._t = 0
        return self._observe()

    def step(self, action: np.ndarray) -> StepResult:
        if self._raw_obs is None:
            raise RuntimeError("call reset() before step()")
        self._raw_obs, _r, _term, _trunc, info = self._env.step(to_metaworld_action(action))
        self._t += 1
        success = bool(info.get("success", 0.0) > 0.5)
        return StepResult(self._observe(), success, success or self._t >= self.max_steps)

    def expert_action(self) -> np.ndarray:
        if self._raw_obs is None:
            raise RuntimeError("call reset() before expert_action()")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return from_metaworld_action(self._expert.get_action(self._raw_obs))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._env is not None:
            self._env.close()
            self._env = None


ENV = MetaWorldEnv
