import pytest

from guardvla.config import ConfigError, apply_overrides
from guardvla.runconfig import EnvConfig, RunConfig, TrainConfig
from guardvla.models.config import ModelConfig
from guardvla.run.presets import PRESETS, get_preset


def test_validation_names_field_and_value():
    with pytest.raises(ConfigError, match=r"TrainConfig.lr must be > 0 \(got -1.0\)"):
        TrainConfig(lr=-1.0)
    with pytest.raises(ConfigError, match="hidden_size must be divisible"):
        ModelConfig(hidden_size=100, num_heads=3)


def test_unknown_task_has_did_you_mean():
    with pytest.raises(ConfigError, match="did you mean 'drawer-close'"):
        EnvConfig(tasks=("drawer-clos",))


def test_overrides_parse_by_type():
    cfg = apply_overrides(get_preset("smoke"), ["train.steps=7", "train.lr=1e-3", "train.lora=true",
                                                 "env.tasks=reach,push", "model.family=adapter-compact"])
    assert cfg.train.steps == 7 and cfg.train.lr == 1e-3 and cfg.train.lora is True
    assert cfg.env.tasks == ("reach", "push") and cfg.model.family == "adapter-compact"


@pytest.mark.parametrize("bad,match", [("train.stps=3", "did you mean 'steps'"), ("train=3", "is a section"),
                                       ("train.steps=abc", "expects an integer"), ("nokey", "must look like")])
def test_bad_overrides(bad, match):
    with pytest.raises(ConfigError, match=match):
        apply_overrides(get_preset("smoke"), [bad])


def test_override_revalidates():
    with pytest.raises(ConfigError, match="batch_size must be > 0"):
        apply_overrides(get_preset("smoke"), ["train.batch_size=0"])


def test_base_and_suite_must_be_disjoint():
    with pytest.raises(ConfigError, match="disjoint"):
        apply_overrides(get_preset("smoke"), ["base.tasks=drawer-close"])


@pytest.mark.parametrize("name", list(PRESETS))
def test_presets_round_trip(name, tmp_path):
    cfg = get_preset(name)
    cfg.save(tmp_path / "c.json")
    assert RunConfig.load(tmp_path / "c.json") == cfg


def test_unknown_preset():
    with pytest.raises(ConfigError, match="did you mean 'quick'"):
        get_preset("quik")


def test_fields_added_later_keep_cache_names_at_their_default():
    import dataclasses

    from guardvla.config import hash_view, config_hash
    from guardvla.training.config import TrainConfig

    a = TrainConfig()
    assert "snapshot_every" not in hash_view(a.to_dict())  # the shipped base and task models keep their names
    assert config_hash(a) != config_hash(dataclasses.replace(a, snapshot_every=100))


PRESET_HASHES = {"smoke": "d080159871", "quick": "b09586ae1b", "default": "60c8ee5d9a", "paper": "65aa423d06",
                 "causal": "d3a6605263", "adapter-compact": "a9e6bd8ce1", "pi-compact": "6a56a1ede7",
                 "oft-paper-size": "9214aa924d", "adapter-paper-size": "b55d2283e8", "pi-paper-size": "2a3b691eea",
                 "libero": "a99b6128e7", "libero-default": "f75d3f72bb"}
"""Every preset's config hash (output and cache folders left out), as the benchmarks' stamps hold it. Every
preset but paper changed on purpose when it began to draw its secret and carrier key (issue 51)."""


def test_a_new_config_field_at_its_default_leaves_every_presets_hash():
    """The results files' stamps (frontier.json, robustness*.json) and cache names hold these hashes: a field
    added to a config must be in HASH_NEUTRAL at its default, or every measured point is dropped as measured under
    other settings. A preset changed on purpose changes its hash here too (and its runs are measured again)."""
    import dataclasses

    from guardvla.config import config_hash
    from guardvla.run.presets import PRESETS

    got = {n: config_hash(dataclasses.replace(c, output_dir="", cache_dir="")) for n, c in PRESETS.items()}
    assert got == PRESET_HASHES


def test_the_run_layout_names_every_folder_of_a_run_once():
    from pathlib import Path

    from guardvla.run.layout import RunLayout
    from guardvla.run.presets import get_preset

    cfg = get_preset("smoke")
    lay = RunLayout.of(cfg)
    assert lay.root == Path(cfg.output_dir) / cfg.name
    assert lay.model("clean-1") == lay.root / "models" / "clean-1"
    assert lay.scores("clean-1", "abc") == lay.root / "observed" / "clean-1" / "scores-abc.npy"
    assert (lay.key(), lay.key("x"), lay.study_key("x")) == (lay.root / "key", lay.root / "key-x", lay.root / "keys" / "x")
    with pytest.raises(ValueError, match="attack folder"):
        lay.attacks("elsewhere")
