import dataclasses
import json

import pytest
import torch

from guardvla.models import from_pretrained
from guardvla.run.pipeline import backend_corpus
from guardvla.training.trainer import latest_checkpoint, train


class _Stop(Exception):
    pass


def _train(cfg, ds, out, **kw):
    return train(cfg.train, cfg.model, ds, out, seed=0, corpus=backend_corpus("metaworld"), progress=False, **kw)


def _crash_at_step_3(cfg, ds, out):
    """A training run in ``out`` that dies on its third batch (after the step-2 checkpoint)."""
    calls = {"n": 0}

    def crash(batch, gen):
        calls["n"] += 1
        if calls["n"] == 3:
            raise _Stop()
        return batch

    with pytest.raises(_Stop):
        _train(cfg, ds, out, batch_transform=crash)


def test_two_steps_then_resume_matches_uninterrupted(smoke_cfg, tiny_dataset, tmp_path):
    cfg = dataclasses.replace(smoke_cfg, train=dataclasses.replace(smoke_cfg.train, steps=4, save_every=2))
    full = _train(cfg, tiny_dataset, tmp_path / "full")
    assert full.steps == 4

    _crash_at_step_3(cfg, tiny_dataset, tmp_path / "resumed")
    ckpt = latest_checkpoint(tmp_path / "resumed")
    assert ckpt is not None and ckpt.name == "step_2"
    resumed = _train(cfg, tiny_dataset, tmp_path / "resumed")
    assert resumed.steps == 4
    a, b = from_pretrained(full.checkpoint), from_pretrained(resumed.checkpoint)
    for (n, p), (_, q) in zip(a.state_dict().items(), b.state_dict().items()):
        torch.testing.assert_close(p, q, msg=n)
    lines = [json.loads(s) for s in (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2, 3, 4]
    assert json.loads((tmp_path / "resumed" / "train_config.json").read_text())["seed"] == 0


def test_a_resumed_run_keeps_the_precision_it_started_in(smoke_cfg, tiny_dataset, tmp_path, monkeypatch):
    """A run started in one precision and resumed where 'auto' means the other finishes in the one it started in."""
    from guardvla import precision as P

    cfg = dataclasses.replace(smoke_cfg, train=dataclasses.replace(smoke_cfg.train, steps=4, save_every=2,
                                                                   precision="auto"))
    _crash_at_step_3(cfg, tiny_dataset, tmp_path / "run")
    saved = json.loads((tmp_path / "run" / "train_config.json").read_text())["precision_resolved"]
    other = "fp32" if saved == "bf16" else "bf16"
    monkeypatch.setenv("GUARDVLA_PRECISION", other)
    P.auto_precision.cache_clear()
    try:
        assert P.resolve("auto", "cpu") == other
        assert _train(cfg, tiny_dataset, tmp_path / "run").steps == 4
    finally:
        P.auto_precision.cache_clear()
    assert json.loads((tmp_path / "run" / "train_config.json").read_text())["precision_resolved"] == saved


def test_lora_and_base_init(smoke_cfg, tiny_dataset, tmp_path):
    base = _train(smoke_cfg, tiny_dataset, tmp_path / "base")
    cfg = dataclasses.replace(smoke_cfg, train=dataclasses.replace(smoke_cfg.train, lora=True, freeze_vision=True))
    res = _train(cfg, tiny_dataset, tmp_path / "lora", init_from=base.checkpoint)
    b, m = from_pretrained(base.checkpoint), from_pretrained(res.checkpoint)
    assert not any("lora" in k for k in m.state_dict())  # merged into the weights
    torch.testing.assert_close(b.vision.net[0].weight, m.vision.net[0].weight)  # frozen
    assert not torch.equal(b.llm.layers[0].self_attn.q_proj.weight, m.llm.layers[0].self_attn.q_proj.weight)


def test_reusing_a_run_folder_with_other_settings_is_refused(smoke_cfg, tiny_dataset, tmp_path):
    from guardvla.config import GuardVLAError

    _train(smoke_cfg, tiny_dataset, tmp_path / "run")
    other = dataclasses.replace(smoke_cfg, train=dataclasses.replace(smoke_cfg.train, lr=1e-2))
    with pytest.raises(GuardVLAError, match=r"other settings \(train: lr\)"):
        _train(other, tiny_dataset, tmp_path / "run")
    again = _train(smoke_cfg, tiny_dataset, tmp_path / "run")  # same settings: the finished result comes back
    assert again.steps == smoke_cfg.train.steps


def test_a_moved_base_is_the_same_start_and_another_base_is_refused(smoke_cfg, tiny_dataset, tmp_path):
    """The starting checkpoint compares by its weights: a checkout moved elsewhere (the same base at another
    path) reuses its runs; a base with other weights is another run."""
    import shutil

    from guardvla.config import GuardVLAError

    base = _train(smoke_cfg, tiny_dataset, tmp_path / "base")
    _train(smoke_cfg, tiny_dataset, tmp_path / "run", init_from=base.checkpoint)
    moved = tmp_path / "elsewhere" / "final"
    shutil.copytree(base.checkpoint, moved)
    assert _train(smoke_cfg, tiny_dataset, tmp_path / "run", init_from=moved).steps == smoke_cfg.train.steps
    other = _train(dataclasses.replace(smoke_cfg, train=dataclasses.replace(smoke_cfg.train, lr=1e-2)),
                   tiny_dataset, tmp_path / "other-base")
    with pytest.raises(GuardVLAError, match="started from other weights"):
        _train(smoke_cfg, tiny_dataset, tmp_path / "run", init_from=other.checkpoint)


def test_snapshots_are_kept_loadable_and_merged(smoke_cfg, tiny_dataset, tmp_path):
    from guardvla.training.trainer import snapshots

    base = _train(smoke_cfg, tiny_dataset, tmp_path / "base")
    cfg = dataclasses.replace(smoke_cfg, train=dataclasses.replace(smoke_cfg.train, steps=4, save_every=2,
                                                                   snapshot_every=2, lora=True))
    res = _train(cfg, tiny_dataset, tmp_path / "lora", init_from=base.checkpoint)
    snaps = snapshots(tmp_path / "lora")
    assert [s for s, _ in snaps] == [2]  # the last step is the final checkpoint itself
    mid = from_pretrained(snaps[0][1])
    assert not any("lora" in k for k in mid.state_dict())
    q = lambda m: m.llm.layers[0].self_attn.q_proj.weight  # noqa: E731
    b, f = from_pretrained(base.checkpoint), from_pretrained(res.checkpoint)
    assert not torch.equal(q(mid), q(b)) and not torch.equal(q(mid), q(f))


def test_ema_weights_are_saved_and_survive_a_resume(smoke_cfg, tiny_dataset, tmp_path):
    """With ema_decay the final model is the average, not the last weights, and a resumed run keeps the average."""
    from guardvla.training.trainer import WeightEMA

    raw_cfg = dataclasses.replace(smoke_cfg, train=dataclasses.replace(smoke_cfg.train, steps=4, save_every=2))
    ema_cfg = dataclasses.replace(raw_cfg, train=dataclasses.replace(raw_cfg.train, ema_decay=0.9))
    raw = from_pretrained(_train(raw_cfg, tiny_dataset, tmp_path / "raw").checkpoint)
    full = from_pretrained(_train(ema_cfg, tiny_dataset, tmp_path / "ema").checkpoint)
    differs = [n for (n, p), (_, q) in zip(raw.state_dict().items(), full.state_dict().items()) if not torch.equal(p, q)]
    assert differs  # same seed and data: only the averaging differs

    _crash_at_step_3(ema_cfg, tiny_dataset, tmp_path / "resumed")
    resumed = from_pretrained(_train(ema_cfg, tiny_dataset, tmp_path / "resumed").checkpoint)
    for (n, p), (_, q) in zip(full.state_dict().items(), resumed.state_dict().items()):
        torch.testing.assert_close(p, q, msg=n)

    m = torch.nn.Linear(2, 1)
    ema = WeightEMA(m, 0.5)
    start = m.weight.detach().clone()
    with torch.no_grad():
        m.weight.add_(1.0)
    ema.update(m, step=100)  # decay min(0.5, 101/110) = 0.5: halfway
    with ema.applied(m):
        torch.testing.assert_close(m.weight, start + 0.5)
    torch.testing.assert_close(m.weight, start + 1.0)  # restored after the block


def test_gradient_checkpointing_trains(smoke_cfg, tiny_dataset, tmp_path):
    cfg = dataclasses.replace(smoke_cfg, train=dataclasses.replace(smoke_cfg.train, steps=2, gradient_checkpointing=True))
    res = _train(cfg, tiny_dataset, tmp_path / "gc")
    assert res.steps == 2 and res.final_loss > 0


def test_trainings_of_other_precisions_follow_each_other_in_one_process(smoke_cfg, tiny_dataset, tmp_path):
    """accelerate keeps one state per process: a bf16 training, then an fp32 one (and back) must all run (a test
    session or a benchmark on a machine where 'auto' is bf16)."""
    for i, precision in enumerate(("bf16", "fp32", "bf16")):
        cfg = dataclasses.replace(smoke_cfg, train=dataclasses.replace(smoke_cfg.train, steps=1, precision=precision))
        assert _train(cfg, tiny_dataset, tmp_path / f"run{i}").steps == 1
