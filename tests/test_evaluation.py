import pytest

from guardvla.evaluation.rollout import evaluate
from guardvla.evaluation.stats import wilson_interval
from guardvla.run.pipeline import backend_corpus
from guardvla.training.trainer import train


def test_wilson_golden():
    lo, hi = wilson_interval(35, 50)
    assert (round(lo, 4), round(hi, 4)) == (0.5625, 0.8090)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_rollout_smoke(smoke_cfg, tiny_dataset, tmp_path):
    res = train(smoke_cfg.train, smoke_cfg.model, tiny_dataset, tmp_path / "m", seed=0,
                corpus=backend_corpus("metaworld"), progress=False)
    import dataclasses

    ev_cfg = dataclasses.replace(smoke_cfg.eval, episodes_per_task=1, max_steps=10, videos=1)
    out = evaluate(res.checkpoint, "metaworld", ("drawer-close",), ev_cfg, 64, video_dir=tmp_path / "v")
    assert out["episodes"] == 1 and out["per_task"]["drawer-close"]["mean_steps"] == 10
    assert list((tmp_path / "v").glob("drawer-close_000_*.gif"))
    expert = evaluate(None, "metaworld", ("drawer-close",), dataclasses.replace(ev_cfg, max_steps=150), 64,
                      expert=True)
    assert expert["sr"] == 1.0


def test_kept_envs_and_pool_give_the_same_rollouts(smoke_cfg, tiny_dataset, tmp_path):
    """Envs kept for the next evaluation (and the kept worker pool) reset to exactly what fresh ones give."""
    import dataclasses

    import numpy as np

    from guardvla.evaluation import rollout as R

    res = train(smoke_cfg.train, smoke_cfg.model, tiny_dataset, tmp_path / "m", seed=0,
                corpus=backend_corpus("metaworld"), progress=False)
    ev_cfg = dataclasses.replace(smoke_cfg.eval, episodes_per_task=2, max_steps=16)

    def run(workers):
        out = evaluate(res.checkpoint, "metaworld", ("drawer-close",), dataclasses.replace(ev_cfg, num_workers=workers),
                       64, record_queries=2)
        return [q["proprio"] for q in out["queries"]], [q["image_third"] for q in out["queries"]]

    def same(a, b):
        return all(len(x) == len(y) and all(np.array_equal(u, v) for u, v in zip(x, y)) for x, y in zip(a, b))

    R.close_envs()
    fresh = run(1)
    assert R._ENVS, "metaworld envs are kept for the next evaluation"
    assert same(fresh, run(1))  # the same envs, reset: exactly the same rollouts
    pooled = run(2)  # new worker processes, new envs (one per worker: the policy's batch differs, not the envs)
    assert same(pooled, run(2))  # the kept workers and their kept envs
    assert all(np.allclose(u, v, atol=1e-5) for u, v in zip(fresh[0], pooled[0]))
    R.close_envs()
    assert not R._ENVS


@pytest.mark.parametrize("workers", [1, 2])
def test_rollouts_show_a_progress_bar_of_finished_trials(smoke_cfg, capsys, workers):
    """progress=True counts every finished trial, from the worker processes too; progress=False prints nothing."""
    import dataclasses

    ev_cfg = dataclasses.replace(smoke_cfg.eval, episodes_per_task=2, max_steps=20, num_workers=workers, batch_envs=1)
    tasks = ("drawer-close", "window-open")
    evaluate(None, "metaworld", tasks, ev_cfg, 64, expert=True, progress=True, desc="probe rollouts")
    err = capsys.readouterr().err
    assert "probe rollouts" in err and "4/4" in err, err[-500:]
    evaluate(None, "metaworld", tasks, ev_cfg, 64, expert=True, progress=False)
    assert capsys.readouterr().err == ""
