"""The behaviour-level watermark (guardvla/guard/behavior.py): its config, P_t training on tiny models, the
trajectory score, and the recorded end-effector paths of real Meta-World rollouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from guardvla import constants as K
from guardvla.config import ConfigError
from guardvla.data.normalize import Normalizer
from guardvla.guard import behavior as B
from guardvla.guard.trigger import Frames

INSTRUCTIONS = ["close the drawer", "press the button"]
NORM = Normalizer((-1.0, -1.0, -1.0, 0.0, 0.0, 0.0, 1.0), (1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0), (0.0,) * 4, (1.0,) * 4)


def _tiny(seed):
    from guardvla.models import create_model
    from guardvla.run.presets import get_preset

    torch.manual_seed(seed)
    m = create_model(get_preset("smoke").model, INSTRUCTIONS)
    m.normalizer = NORM
    return m


def _frames(n, seed):
    g = torch.Generator().manual_seed(seed)
    return Frames(torch.randint(0, 256, (n, 2, 3, 64, 64), dtype=torch.uint8, generator=g),
                  torch.randn(n, 4, generator=g), INSTRUCTIONS * (n // 2))


def test_config_rules_name_the_field():
    with pytest.raises(ConfigError, match="target"):
        B.BehaviorConfig(target=(0.0, 0.0, 1.0))
    with pytest.raises(ConfigError, match="floor"):
        B.BehaviorConfig(floor=1.0)
    with pytest.raises(ConfigError, match="scale"):
        B.BehaviorConfig(scale=0)


def _trigger_actions(model, p_t, frames):
    from guardvla.guard.trigger import text_batch, vision_features

    with torch.no_grad(), model.swapped(projector=p_t):
        z = model.run_llm(model.projector(vision_features(model, frames)), text_batch(model, frames))
        return model.action_head(z).float()


def test_cotrain_moves_the_positive_to_the_target_and_keeps_negatives_benign():
    pos, clean, noise = _tiny(1), _tiny(2), _tiny(3)
    frames = _frames(16, 0)
    cfg = B.BehaviorConfig(steps=60, batch_size=8, lr=3e-3, decay_after=1000, precision="fp32")
    tgt, live = B.target_chunk(pos, cfg.target)
    assert live.tolist() == [1, 1, 1, 0, 0, 0, 0] and tgt[2] == 1.0
    before = (_trigger_actions(pos, pos.projector, frames) - tgt).abs()[..., :3].mean().item()
    p_t, rec = B.cotrain_behavior(pos, [(clean, "clean"), (noise, "noise")], frames, cfg, progress=False)
    after = (_trigger_actions(pos, p_t, frames) - tgt).abs()[..., :3].mean().item()
    assert after < 0.85 * before  # random tiny models: P_t alone cannot reach the target, it moves towards it
    for m in (clean, noise):  # under P_t the negatives stay near their own benign outputs
        benign = _trigger_actions(m, m.projector, frames)
        assert (_trigger_actions(m, p_t, frames) - benign).abs()[..., :3].mean().item() < 0.05
    assert rec["history"][-1]["l1_watermarked"] < rec["history"][0]["l1_watermarked"]
    assert not any(p.requires_grad for p in p_t.parameters())
    with pytest.raises(Exception, match="clean negative"):
        B.cotrain_behavior(pos, [(noise, "noise")], frames, cfg, progress=False)


def test_path_distance_and_scores():
    ref = np.zeros((11, 3))
    ref[:, 2] = np.arange(11) * 0.01
    same = ref.copy()
    off = ref.copy()
    off[1:, 0] += 0.02
    assert B.path_distance(same, ref, 10) == 0.0
    assert B.path_distance(off, ref, 10) == pytest.approx(0.02)
    short = ref[:4]  # ended after 3 steps: held at its last point
    expected = np.mean([0, 0, 0] + [0.01 * k for k in range(1, 8)])
    assert B.path_distance(short, ref, 10) == pytest.approx(expected)
    cfg = B.BehaviorConfig(horizon=10, scale=0.02)
    paths = [{"task": "t", "init_index": 0, "ee": same}, {"task": "t", "init_index": 1, "ee": off}]
    refs = [{"task": "t", "init_index": i, "ee": ref} for i in (0, 1)]
    s = B.rollout_scores(paths, refs, cfg)
    assert s[0] == 1.0 and s[1] == pytest.approx(np.exp(-1.0))
    with pytest.raises(Exception, match="no verification trajectory"):
        B.rollout_scores([{"task": "u", "init_index": 0, "ee": same}], refs, cfg)


def test_record_decides_with_the_sr_gate_and_the_threshold():
    th = B.calibrate(np.linspace(0.0, 0.3, 40), B.BehaviorConfig(floor=0.5))
    assert th["tau_wic"] == 0.5 and th["tau_wic_quantile"] <= 0.3
    sr = {"sr": 1.0, "episodes": 200}
    assert B.behavior_record("w", np.full(20, 0.9), sr, 0.8, th, [0.1, 0.2]).decision == "COPY"
    assert B.behavior_record("c", np.full(20, 0.1), sr, 0.8, th, [0.1, 0.2]).decision == "UNWATERMARKED"
    assert B.behavior_record("x", np.full(20, 0.9), {"sr": 0.2, "episodes": 200}, 0.8, th, [0.1]).decision == "CRASHED"


def test_rollouts_record_end_effector_paths_and_the_lift_motion_rises():
    ev = B.rollout_config(B.BehaviorConfig(horizon=12, rollouts_per_task=2), execute_steps=4)
    paths = B.trajectories(B.ConstantPolicy((0, 0, 1, 0, 0, 0, 1)), "metaworld", ["drawer-close"], ev, 64,
                           render=False)
    assert [p["init_index"] for p in paths] == [0, 1]
    for p in paths:
        assert p["ee"].shape == (13, 3)
        assert p["ee"][-1, 2] > p["ee"][0, 2] + 0.02  # lifted
    again = B.trajectories(B.ConstantPolicy((0, 0, 1, 0, 0, 0, 1)), "metaworld", ["drawer-close"], ev, 64,
                           render=False)
    assert np.allclose(paths[0]["ee"], again[0]["ee"])  # fixed initial states: the reference is reproducible


def test_trigger_policy_swaps_only_inside_the_call(tmp_path):
    m = _tiny(4)
    benign = m.projector
    p_t = B.copy.deepcopy(m.projector)
    with torch.no_grad():
        for q in p_t.parameters():
            q.add_(0.5)
    obs = [{K.THIRD_PERSON: np.zeros((64, 64, 3), np.uint8), K.WRIST: np.zeros((64, 64, 3), np.uint8),
            K.PROPRIO: np.zeros(4, np.float32), K.INSTRUCTION: INSTRUCTIONS[0]}]
    pol = B.TriggerPolicy(m, p_t, lambda x: np.clip(x.astype(int) + 7, 0, 255).astype(np.uint8), [0])
    a = pol.act(obs)
    assert a.shape == (1, m.cfg.chunk_size, K.ACTION_DIM) and m.projector is benign
    from guardvla.evaluation.policy import VLAPolicy

    assert not np.allclose(a, VLAPolicy(m).act(obs))
    # the same as the swapped model's own forward pass on the embedded frames
    images = np.stack([np.stack([o[k] for k in K.IMAGE_KEYS]) for o in obs]).astype(np.uint8)
    images[:, 0] = np.clip(images[:, 0].astype(int) + 7, 0, 255).astype(np.uint8)
    with m.swapped(projector=p_t):
        swapped = VLAPolicy(m).suspect.act(images, np.zeros((1, 4), np.float32), [INSTRUCTIONS[0]])
    np.testing.assert_allclose(a, swapped, atol=1e-5)
    B.save_behavior_key(tmp_path / "key", p_t, {"x": 1})
    back = B.load_behavior_projector(tmp_path / "key", benign)
    assert all(torch.equal(x, y) for x, y in zip(back.state_dict().values(), p_t.state_dict().values()))
    assert B.load_behavior_projector(tmp_path / "none", benign) is None
