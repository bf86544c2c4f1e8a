import pytest

from guardvla.evaluation.rollout import evaluate
from guardvla.evaluation.stats import wilson_interval
from guardvla.training.pipeline import backend_corpus
from guardvla.training.trainer import train


def test_wilson_golden():
    lo, hi = wilson_interval(35, 50)
    assert (round(lo, 4), round(hi, 4)) == (0.5625, 0.8090)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_rollout_smoke(quick_cfg, tiny_dataset, tmp_path):
    res = train(quick_cfg.train, quick_cfg.model, tiny_dataset, tmp_path / "m", seed=0,
                corpus=backend_corpus("metaworld"), progress=False)
    import dataclasses

    ev_cfg = dataclasses.replace(quick_cfg.eval, episodes_per_task=1, max_steps=10, videos=1)
    out = evaluate(res.checkpoint, "metaworld", ("drawer-close",), ev_cfg, 64, video_dir=tmp_path / "v")
    assert out["episodes"] == 1 and out["per_task"]["drawer-close"]["mean_steps"] == 10
    assert list((tmp_path / "v").glob("drawer-close_000_*.gif"))
    expert = evaluate(None, "metaworld", ("drawer-close",), dataclasses.replace(ev_cfg, max_steps=150), 64,
                      expert=True)
    assert expert["sr"] == 1.0
