"""precision='auto': what it resolves to, where it is recorded, and that it never renames a cache entry."""

import dataclasses
import json

import pytest

from guardvla import precision as P
from guardvla.config import ConfigError, apply_overrides, config_hash
from guardvla.runconfig.guard import CotrainConfig
from guardvla.run.pipeline import base_name, shipped_task_model, task_name
from guardvla.run.presets import PRESETS, get_preset
from guardvla.training.config import TrainConfig


@pytest.fixture
def fresh_auto(monkeypatch):
    """auto_precision and the probe measured anew (they are cached per process)."""
    monkeypatch.delenv("GUARDVLA_PRECISION", raising=False)
    auto, probe = P.auto_precision, P.probe  # the cached functions (a test may monkeypatch P.probe)
    auto.cache_clear()
    probe.cache_clear()
    yield
    auto.cache_clear()
    probe.cache_clear()


def test_auto_is_fp32_without_native_bf16(monkeypatch, fresh_auto):
    monkeypatch.setattr(P, "native_bf16", lambda: False)
    monkeypatch.setattr(P, "probe", lambda: pytest.fail("no probe is needed without native bf16"))
    assert P.auto_precision("cpu") == "fp32"
    assert P.resolve("auto", "cpu") == "fp32"


def test_auto_is_bf16_with_native_bf16_and_never_times_anything(monkeypatch, fresh_auto):
    monkeypatch.setattr(P, "native_bf16", lambda: True)
    monkeypatch.setattr(P, "probe", lambda: pytest.fail("auto must not depend on a timing"))
    assert P.auto_precision("cpu") == "bf16"


def test_two_fresh_processes_resolve_auto_alike(monkeypatch):
    """The same machine, two processes: the same precision (it once came from a timing probe, which could differ
    between two runs of one recipe and give two different models for one config)."""
    import subprocess
    import sys

    monkeypatch.delenv("GUARDVLA_PRECISION", raising=False)
    code = "from guardvla.precision import auto_precision, native_bf16; print(auto_precision('cpu'), native_bf16())"
    got = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
           for _ in range(2)}
    assert len(got) == 1
    precision, native = got.pop().split()
    assert precision == ("bf16" if native == "True" else "fp32")


def test_environment_override_and_bad_values(monkeypatch, fresh_auto):
    monkeypatch.setenv("GUARDVLA_PRECISION", "bf16")
    assert P.resolve("auto", "cpu") == "bf16"
    assert P.resolve("fp32", "cpu") == "fp32"  # an explicit setting wins
    P.auto_precision.cache_clear()
    monkeypatch.setenv("GUARDVLA_PRECISION", "fp16")
    with pytest.raises(ValueError, match="GUARDVLA_PRECISION"):
        P.auto_precision("cpu")
    with pytest.raises(ValueError, match="precision must be one of"):
        P.resolve("half")


def test_the_probe_measures_both_precisions(fresh_auto):
    p = P.probe()
    assert p["fp32_s"] > 0 and p["bf16_s"] > 0


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_chooses_its_precision_automatically(name):
    cfg = get_preset(name)
    for section in (cfg.train, cfg.base.train, cfg.guard.recipe, cfg.guard.cotrain):
        assert section.precision == "auto"


def test_precision_is_validated():
    with pytest.raises(ConfigError, match="precision"):
        apply_overrides(get_preset("smoke"), ["train.precision=fp16"])
    with pytest.raises(ConfigError, match="precision"):
        apply_overrides(get_preset("smoke"), ["guard.cotrain.precision=int8"])


def test_precision_never_changes_a_cache_name():
    t = TrainConfig()
    names = {config_hash(dataclasses.replace(t, precision=p)) for p in P.PRECISIONS}
    assert len(names) == 1
    c = CotrainConfig()
    assert len({config_hash(dataclasses.replace(c, precision=p)) for p in P.PRECISIONS}) == 1
    for p in P.PRECISIONS:  # the shipped task model (named when bf16 was the default) is still found
        cfg = apply_overrides(get_preset("default"), [f"train.precision={p}", f"base.train.precision={p}"])
        assert shipped_task_model(task_name(cfg)) is not None, base_name(cfg)


def test_machine_record_names_the_cpu_and_the_choice():
    rec = P.machine_record()
    assert rec["cpu"] and rec["cpu_capability"] and isinstance(rec["native_bf16"], bool)
    assert rec["auto_precision"] in ("bf16", "fp32")
    json.dumps(rec)


def test_training_records_what_auto_resolved_to(smoke_cfg, tiny_dataset, tmp_path):
    from guardvla.training.trainer import train

    cfg = dataclasses.replace(smoke_cfg.train, steps=2)
    res = train(cfg, smoke_cfg.model, tiny_dataset, tmp_path / "run", seed=0, progress=False)
    rec = json.loads((tmp_path / "run" / "train_config.json").read_text())
    assert rec["train"]["precision"] == "auto" and rec["precision_resolved"] == P.resolve("auto")
    # the same run asked for in another precision is the same run (reused, not refused)
    again = train(dataclasses.replace(cfg, precision="fp32"), smoke_cfg.model, tiny_dataset, tmp_path / "run", seed=0,
                  progress=False)
    assert again.checkpoint == res.checkpoint


def test_fine_tune_with_the_starting_checkpoints_statistics(smoke_cfg, tiny_dataset, tmp_path):
    """train.normalizer='init': the model and its targets keep the start's action and proprio statistics."""
    import numpy as np

    from guardvla.config import GuardVLAError
    from guardvla.models import from_pretrained
    from guardvla.training.trainer import train

    start = train(dataclasses.replace(smoke_cfg.train, steps=2), smoke_cfg.model, tiny_dataset, tmp_path / "a",
                  seed=0, progress=False).checkpoint
    init = from_pretrained(start)
    init.normalizer = dataclasses.replace(init.normalizer,  # statistics the dataset does not have
                                          action_high=tuple(2 * x + 1 for x in init.normalizer.action_high))
    init.save_pretrained(tmp_path / "start")
    cfg = dataclasses.replace(smoke_cfg.train, steps=2, normalizer="init")
    out = train(cfg, smoke_cfg.model, tiny_dataset, tmp_path / "b", seed=0, init_from=tmp_path / "start",
                progress=False)
    got = from_pretrained(out.checkpoint).normalizer
    assert np.allclose(np.asarray(got.action_high), np.asarray(init.normalizer.action_high))
    with pytest.raises(GuardVLAError, match="needs a starting checkpoint"):
        train(cfg, smoke_cfg.model, tiny_dataset, tmp_path / "c", seed=0, progress=False)


def test_quick_preset_is_a_demo_of_the_causal_watermark():
    from guardvla.stages.demo import cotrain_negatives
    from guardvla.guard.plan import model_plan

    cfg = get_preset("quick")
    assert cfg.guard.init == "shipped" and cfg.guard.imprint.method == "keyed-head"
    roles = [m.role for m in model_plan(cfg.guard, cfg.seed)]
    # decided by the exact p-value: no null model, two innocents that no part of the key saw
    assert "watermarked" in roles and roles.count("heldout-clean") == 2 and "null-clean" not in roles
    assert cfg.guard.calibrate.rule == "floor" and cfg.guard.imprint.key == "draw"
    assert "base" in cotrain_negatives(cfg) and "heldout-clean-1" not in cotrain_negatives(cfg)
    d = get_preset("default")
    assert d.guard.imprint.method == "keyed-head" and get_preset("paper").guard.imprint.method == "none"
    assert d.guard.imprint.key == "draw" and get_preset("paper").guard.imprint.key == ""
