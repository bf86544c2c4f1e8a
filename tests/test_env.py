import importlib

import numpy as np
import pytest

from guardvla import constants as K
from guardvla.config import ConfigError
from guardvla.envs import BACKENDS, Env, backend_instructions, check_task, make_env
from guardvla.envs.metaworld.env import from_metaworld_action, to_metaworld_action


def test_action_mapping():
    a7 = np.array([0.1, -0.2, 0.3, 0.9, 0.9, 0.9, -1.0])
    np.testing.assert_allclose(to_metaworld_action(a7), [0.1, -0.2, 0.3, -1.0])
    np.testing.assert_allclose(to_metaworld_action(np.full(7, 5.0)), [1, 1, 1, 1])  # clipped
    back = from_metaworld_action(np.array([0.5, 0.0, -0.5, 1.0]))
    np.testing.assert_allclose(back, [0.5, 0, -0.5, 0, 0, 0, 1.0])
    with pytest.raises(ValueError, match="7-D action"):
        to_metaworld_action(np.zeros(4))


def test_observation_shapes_and_determinism():
    with make_env("metaworld", "drawer-close", image_size=48, init_seed=3) as env:
        o1 = env.reset(5)
        assert o1[K.THIRD_PERSON].shape == (48, 48, 3) and o1[K.THIRD_PERSON].dtype == np.uint8
        assert o1[K.WRIST].shape == (48, 48, 3)
        assert o1[K.PROPRIO].shape == (K.PROPRIO_DIM,) and o1[K.PROPRIO].dtype == np.float32
        assert o1[K.INSTRUCTION] == "close the drawer"
        r = env.step(env.expert_action())
        o2 = env.reset(5)
        np.testing.assert_array_equal(o1[K.THIRD_PERSON], o2[K.THIRD_PERSON])
        np.testing.assert_array_equal(o1[K.PROPRIO], o2[K.PROPRIO])
        o3 = env.reset(6)  # another fixed initial state: the drawer is elsewhere
        assert not np.array_equal(o1[K.THIRD_PERSON], o3[K.THIRD_PERSON])
        assert not r.done


def _red_rows(img):
    r, g, b = (img[..., c].astype(int) for c in range(3))
    rows, _ = np.nonzero((r > 120) & (g < 60) & (b < 60))  # the Sawyer arm is red
    return rows.mean()


def test_third_person_view_is_upright():
    """Raising the gripper must move the red arm up in the image (smaller row index): the view is upright."""
    with make_env("metaworld", "drawer-close", image_size=64) as env:
        before = _red_rows(env.reset(0)[K.THIRD_PERSON])
        for _ in range(25):
            obs = env.step(np.array([0, 0, 1.0, 0, 0, 0, -1.0])).obs
        assert _red_rows(obs[K.THIRD_PERSON]) < before - 1


def test_expert_solves_a_task():
    with make_env("metaworld", "drawer-close", image_size=32, render=False) as env:
        env.reset(0)
        for _ in range(env.max_steps):
            r = env.step(env.expert_action())
            if r.done:
                break
        assert r.success


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_backend_folder_provides_the_registry_interface(backend):
    """A backend is a folder: env.py exports its Env class as ENV, tasks.py checks names without a simulator."""
    env_module = importlib.import_module(f"guardvla.envs.{backend}.env")
    assert issubclass(env_module.ENV, Env)
    tasks = importlib.import_module(f"guardvla.envs.{backend}.tasks")
    for fn in ("check_task", "instruction_for", "all_instructions"):
        assert callable(getattr(tasks, fn)), (backend, fn)
    with pytest.raises(ConfigError, match="no-such-task"):
        check_task(backend, "no-such-task")


def test_an_unknown_backend_is_one_line_with_a_suggestion():
    with pytest.raises(ConfigError, match="did you mean 'metaworld'"):
        make_env("metawrld", "drawer-close")
    check_task("metaworld", "drawer-close")
    corpus = backend_instructions("metaworld")
    assert corpus == sorted(set(corpus)) and len(corpus) >= 10
