import json

import numpy as np
import pytest

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.data import format as F
from guardvla.data.generate import generate_dataset
from guardvla.data.loader import BatchSampler, ChunkDataset
from guardvla.data.normalize import Normalizer


def test_dataset_layout_and_round_trip(tiny_dataset):
    meta = F.load_meta(tiny_dataset)
    assert meta.tasks == ("drawer-close", "button-press-topdown") and meta.image_size == 64
    eps = F.list_episodes(tiny_dataset)
    assert len(eps) == 4
    ep = F.read_episode(F.list_episodes(tiny_dataset, "drawer-close")[0])
    t = ep[K.ACTION].shape[0]
    assert ep[K.THIRD_PERSON].shape == (t, 64, 64, 3) and ep[K.THIRD_PERSON].dtype == np.uint8
    assert ep[K.ACTION].shape == (t, K.ACTION_DIM) and ep[K.PROPRIO].shape == (t, K.PROPRIO_DIM)
    assert ep[K.INSTRUCTION] == "close the drawer"
    stats = F.load_stats(tiny_dataset)
    assert len(stats[K.ACTION]["q99"]) == K.ACTION_DIM


def test_write_is_atomic_and_read_back(tmp_path):
    ep = {K.THIRD_PERSON: np.zeros((3, 8, 8, 3), np.uint8), K.WRIST: np.ones((3, 8, 8, 3), np.uint8),
          K.PROPRIO: np.zeros((3, 4)), K.ACTION: np.ones((3, 7)), K.TASK_ID: 1, "init_index": 4,
          K.INSTRUCTION: "hi"}
    path = F.episode_path(tmp_path, "t", 4)
    F.write_episode(path, ep)
    assert [p.name for p in path.parent.iterdir()] == ["ep_00004.npz"]  # no temp files left
    back = F.read_episode(path)
    assert back["init_index"] == 4 and back[K.INSTRUCTION] == "hi"
    np.testing.assert_array_equal(back[K.WRIST], ep[K.WRIST])
    with pytest.raises(ValueError, match="steps"):
        F.write_episode(path, {**ep, K.PROPRIO: np.zeros((2, 4))})


def test_generation_resumes(tmp_path):
    root = tmp_path / "ds"
    generate_dataset(root, "metaworld", ("drawer-close",), 1, 32, progress=False)
    first = F.list_episodes(root)
    mtime = first[0].stat().st_mtime_ns
    generate_dataset(root, "metaworld", ("drawer-close",), 2, 32, progress=False)  # continues, keeps ep 0
    eps = F.list_episodes(root)
    assert len(eps) == 2 and eps[0] == first[0] and eps[0].stat().st_mtime_ns == mtime
    with pytest.raises(GuardVLAError, match="exists with other settings"):
        generate_dataset(root, "metaworld", ("drawer-close",), 2, 48, progress=False)


def test_parallel_generation_gives_the_same_dataset(tmp_path):
    tasks = ("drawer-close", "button-press-topdown")
    one = generate_dataset(tmp_path / "one", "metaworld", tasks, 1, 32, progress=False, workers=1)
    two = generate_dataset(tmp_path / "two", "metaworld", tasks, 1, 32, progress=False, workers=2)
    files = sorted(p.relative_to(one) for p in one.rglob("*.npz"))
    assert len(files) == 2 and files == sorted(p.relative_to(two) for p in two.rglob("*.npz"))
    for f in files:
        a, b = np.load(one / f), np.load(two / f)
        assert all(np.array_equal(a[k], b[k]) for k in a.files)
    assert (one / "stats.json").read_text() == (two / "stats.json").read_text()


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(GuardVLAError, match="no dataset at"):
        ChunkDataset(tmp_path / "none")


def test_loader_chunks(tiny_dataset):
    ds = ChunkDataset(tiny_dataset, chunk_size=8)
    ep = F.read_episode(F.list_episodes(tiny_dataset, "drawer-close")[0])
    norm = ds.normalizer
    t = ep[K.ACTION].shape[0]
    # sample 0 is step 0 of the first drawer-close episode; its chunk is actions 0..7
    np.testing.assert_allclose(ds.actions[0], norm.normalize_action(ep[K.ACTION][:8]), atol=1e-6)
    # past the end the last action repeats
    last = ds.actions[t - 1]
    assert np.allclose(last, last[0])
    b = ds.batch(np.array([0, 1]))
    assert b["images"].shape == (2, 2, 3, 64, 64) and b["actions"].shape == (2, 8, K.ACTION_DIM)
    assert ((ds.actions >= -1) & (ds.actions <= 1)).all()


def test_constant_dimensions_come_back():
    """A gripper command that is always +1 in the data must be +1 after unnormalising, whatever the model says."""
    stats = {K.ACTION: {"q01": [-1, -1, -1, 0, 0, 0, 1], "q99": [1, 1, 1, 0, 0, 0, 1]},
             K.PROPRIO: {"mean": [0, 0, 0, 0], "std": [1, 1, 1, 1]}}
    n = Normalizer.from_stats(stats)
    a = np.array([[0.5, 0, 0, 0, 0, 0, 1.0]], np.float32)
    z = n.normalize_action(a)
    assert z[0, 6] == 0
    out = n.unnormalize_action(np.array([[0.5, 0, 0, 0.3, 0.3, 0.3, -0.7]], np.float32))
    np.testing.assert_allclose(out[0, 3:], [0, 0, 0, 1.0])
    import torch

    t = n.unnormalize_action(torch.zeros(2, 8, 7))
    assert torch.all(t[..., 6] == 1.0) and torch.all(t[..., 3:6] == 0)


def test_normalizer_round_trip():
    stats = {K.ACTION: {"q01": [-1, -2, 0, 0, 0, 0, -1], "q99": [1, 2, 1, 0, 0, 0, 1]},
             K.PROPRIO: {"mean": [0, 0, 0, 0], "std": [1, 2, 1, 1]}}
    n = Normalizer.from_stats(stats)
    a = np.array([[0.5, -1.0, 0.25, 0, 0, 0, 1.0]], np.float32)
    z = n.normalize_action(a)
    np.testing.assert_allclose(z, [[0.5, -0.5, -0.5, 0, 0, 0, 1.0]])
    np.testing.assert_allclose(n.unnormalize_action(z), a, atol=1e-6)
    assert Normalizer.from_dict(json.loads(json.dumps(n.to_dict()))) == n


def test_sampler_state_resumes():
    s1 = BatchSampler(10, 3, seed=1)
    s1.next()
    state = s1.state()
    s2 = BatchSampler(10, 3, seed=99)
    s2.load_state(json.loads(json.dumps(state)))
    assert [s1.next().tolist() for _ in range(5)] == [s2.next().tolist() for _ in range(5)]
