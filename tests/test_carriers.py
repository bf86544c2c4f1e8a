"""Registry-driven carrier tests on rendered Meta-World frames."""

import numpy as np
import pytest
import torch

from guardvla import constants as K
from guardvla.carriers import available_carriers, carrier_config, create_carrier
from guardvla.carriers.secrets import (eligible_noise_secrets, hamming, message_space, parse_message,
                                       sample_noise_secrets)
from guardvla.carriers.transform import SecretTransform
from guardvla.config import ConfigError
from guardvla.data import format as F

OWNER_SECRET = "010101"  # the paper's example message


def _usable(name):
    try:
        create_carrier(name)
        return True
    except ConfigError:  # an optional extra or trained weights missing
        return False


CARRIERS = [n for n in available_carriers() if _usable(n)]


@pytest.fixture(scope="module")
def frames(tiny_dataset):
    eps = [F.read_episode(p) for p in F.list_episodes(tiny_dataset)]
    return np.concatenate([e[K.THIRD_PERSON][::40][:2] for e in eps] + [e[K.WRIST][::40][:2] for e in eps])[:8]


def test_registry():
    assert {"stego-residual", "warp"} <= set(CARRIERS)
    with pytest.raises(ConfigError, match="did you mean 'warp'"):
        create_carrier("wrap")


@pytest.mark.parametrize("name", CARRIERS)
def test_deterministic_shape_dtype(name, frames):
    c = create_carrier(name)
    a, b = c.embed(frames, OWNER_SECRET), c.embed(frames, OWNER_SECRET)
    assert a.shape == frames.shape and a.dtype == np.uint8 and np.array_equal(a, b)
    assert not np.array_equal(a, frames)
    f = c.embed(frames[0].astype(np.float32) / 255, OWNER_SECRET)  # one float frame
    assert f.shape == frames[0].shape and f.dtype == np.float32 and 0 <= f.min() and f.max() <= 1
    t = c.embed(torch.from_numpy(frames[:2]), OWNER_SECRET)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.uint8
    odd = np.ascontiguousarray(np.resize(frames[0], (50, 70, 3)))  # any size
    assert c.embed(odd, OWNER_SECRET).shape == (50, 70, 3)


@pytest.mark.parametrize("name", CARRIERS)
def test_different_secrets_differ(name, frames):
    c = create_carrier(name)
    r1 = c.field(frames[:4], "010101")
    r2 = c.field(frames[:4], "101010")
    r3 = c.field(frames[:4], "010100")
    assert not np.allclose(r1, r2) and not np.allclose(r1, r3)
    if c.keyed:
        other_key = create_carrier(name, carrier_config(name, key=7))
        assert not np.allclose(r1, other_key.field(frames[:4], "010101"))


@pytest.mark.parametrize("name", CARRIERS)
@pytest.mark.parametrize("bad,match", [
    (np.zeros((4, 32, 32), np.uint8), "shape"), (np.zeros((2, 32, 32, 3), np.int32), "dtype"),
    (np.full((2, 32, 32, 3), 2.0, np.float32), r"\[0, 1\]"), (np.zeros((2, 4, 4, 3), np.uint8), "at least 8x8")])
def test_bad_images(name, bad, match):
    with pytest.raises(ConfigError, match=match):
        create_carrier(name).embed(bad, OWNER_SECRET)


@pytest.mark.parametrize("msg,match", [("0101", "has 4 bits"), ("01010x", "0s and 1s"), ([0, 1, 2, 0, 1, 0], "only 0s")])
def test_bad_messages(msg, match, frames):
    with pytest.raises(ConfigError, match=match):
        create_carrier("stego-residual").embed(frames[:1], msg)


@pytest.fixture(scope="module")
def frames128():
    from guardvla.envs import make_env

    out = []
    for task in ("drawer-close", "door-open"):
        with make_env("metaworld", task, image_size=128) as env:
            for i in range(3):
                obs = env.reset(i)
                for _ in range(10):
                    obs = env.step(env.expert_action()).obs
                out += [obs[K.THIRD_PERSON], obs[K.WRIST]]
    return np.stack(out)


def test_stego_residual_decodes_rendered_frames(frames128):
    c = create_carrier("stego-residual")
    for msg in ("010101", "111000", "000000"):
        bits = c.decode(c.embed(frames128, msg))
        assert (bits == np.array(parse_message(msg, 6))).all()
    mse = ((c.embed(frames128, OWNER_SECRET).astype(float) - frames128) ** 2).mean()
    assert 10 * np.log10(255**2 / mse) > 38
    assert (c.decode(frames128) == np.array(parse_message(OWNER_SECRET, 6))).mean() < 0.9  # unmarked frames


def test_stego_residual_is_sample_specific(frames):
    c = create_carrier("stego-residual")
    r = c.field(frames[:2], OWNER_SECRET)
    assert not np.allclose(r[0], r[1])  # the texture mask differs per frame


def test_noise_secret_rules():
    owner = parse_message(OWNER_SECRET, 6)
    pool = eligible_noise_secrets(owner, min_hamming=3)
    assert owner not in pool and all(hamming(m, owner) >= 3 for m in pool) and len(pool) == 42
    assert len(eligible_noise_secrets(owner)) == 63
    warp = create_carrier("warp")
    close = eligible_noise_secrets(owner, 1, warp.similarity, 0.2)
    assert close and all(warp.similarity(m, owner) <= 0.2 for m in close)
    draws = sample_noise_secrets(pool, 100, np.random.default_rng(0))
    assert len(set(draws)) > 10 and all(d in pool for d in draws)
    with pytest.raises(ConfigError, match="no noise secret"):
        eligible_noise_secrets(owner, min_hamming=7)
    assert len(message_space(6)) == 64


def test_secret_transform_modes(frames):
    c = create_carrier("stego-residual")
    imgs = torch.from_numpy(frames[:6]).permute(0, 3, 1, 2)
    batch = {"images": torch.stack([imgs, imgs], 1)}  # (B, 2 views, 3, H, W)
    owner = parse_message(OWNER_SECRET, 6)
    clean = SecretTransform(c, "clean", owner)(batch)
    assert clean["images"] is batch["images"]
    wm = SecretTransform(c, "owner", owner, views=(K.THIRD_PERSON,))(batch)["images"]
    assert torch.equal(wm[:, 1], batch["images"][:, 1]) and not torch.equal(wm[:, 0], batch["images"][:, 0])
    pool = eligible_noise_secrets(owner, 2)
    g = torch.Generator().manual_seed(0)
    noise = SecretTransform(c, "noise", owner, pool)(batch, g)["images"]
    bits = c.decode(noise[:, 0].permute(0, 2, 3, 1).numpy())
    assert all(tuple(b) in pool for b in bits.tolist())
    with pytest.raises(ConfigError, match="views"):
        SecretTransform(c, "owner", owner, views=("left",))


@pytest.mark.parametrize("name", [n for n in CARRIERS if create_carrier(n).has_decoder])
def test_every_decoder_reads_its_message(name, frames):
    c = create_carrier(name)
    bits = c.decode(c.embed(frames, "110100"))
    assert (bits == np.array([1, 1, 0, 1, 0, 0])).mean() >= 0.95


def test_stegastamp_trains_and_loads(tiny_dataset, tmp_path, frames):
    from guardvla.carriers.stegastamp.train import train_stegastamp

    with pytest.raises(ConfigError, match="no trained weights"):
        create_carrier("stegastamp", carrier_config("stegastamp", weights=str(tmp_path / "none")))
    report = train_stegastamp(tiny_dataset, tmp_path / "ss", steps=3, batch_size=4, crop=32, progress=False)
    assert set(report) >= {"heldout_psnr_db", "heldout_bit_acc", "heldout_bit_acc_jpeg75", "heldout_bit_acc_crop"}
    assert report["shipped"] is False and "0.99" in report["ship_rule"]  # 3 steps are near chance
    assert train_stegastamp(tiny_dataset, tmp_path / "ss", steps=3, batch_size=4, crop=32, progress=False) == report
    assert train_stegastamp(tiny_dataset, tmp_path / "ss", steps=2, batch_size=4, crop=32, progress=False)["steps"] == 2
    c = create_carrier("stegastamp", carrier_config("stegastamp", weights=str(tmp_path / "ss")))
    out = c.embed(frames[:2], OWNER_SECRET)
    assert out.shape == frames[:2].shape and c.decode(out).shape == (2, 6)


def test_the_shipped_stegastamp_weights_carry_the_owners_secret(frames):
    """The weights in guardvla/carriers/stegastamp/weights (benchmarks/stegastamp_train.py's, which passed the rule
    for shipping) load with no weights option and read the owner's secret back from frames they marked."""
    from guardvla.carriers.stegastamp.carrier import shipped_weights

    assert shipped_weights() is not None
    c = create_carrier("stegastamp")
    marked = c.embed(frames, OWNER_SECRET)
    assert marked.shape == frames.shape and marked.dtype == frames.dtype
    bits = np.asarray(c.decode(marked))
    assert (bits == np.asarray(parse_message(OWNER_SECRET, 6))).mean() >= 0.9, bits
