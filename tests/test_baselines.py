"""The conventional baselines (guardvla/baselines/), registry-driven: every one builds on a protected model, scores
the model itself as the most similar, and responds to another model."""

from __future__ import annotations

import pytest
import torch

from guardvla.baselines import available_baselines, create_baseline
from guardvla.config import ConfigError
from guardvla.guard.trigger import Frames


def _tiny(seed):
    from guardvla.models import create_model
    from guardvla.run.presets import get_preset

    torch.manual_seed(seed)
    return create_model(get_preset("smoke").model, ["close the drawer", "press the button"])


def _frames(n, seed):
    g = torch.Generator().manual_seed(seed)
    return Frames(torch.randint(0, 256, (n, 2, 3, 64, 64), dtype=torch.uint8, generator=g),
                  torch.randn(n, 4, generator=g), ["close the drawer", "press the button"] * (n // 2))


def test_registry_lists_both_baselines_and_bad_options_are_refused():
    assert available_baselines() == ["adversarial", "fingerprint"]
    with pytest.raises(ConfigError, match="eps"):
        create_baseline("fingerprint", ["eps=0"])
    with pytest.raises(ConfigError, match="unknown baseline"):
        create_baseline("ipguard")


@pytest.mark.parametrize("name", available_baselines())
def test_baseline_builds_and_scores(name):
    protected, other = _tiny(1), _tiny(2)
    b = create_baseline(name, ["queries=8", "steps=3", "batch_size=4"])
    b.build(protected, _frames(8, 0), _frames(8, 1))
    own, theirs = b.score(protected), b.score(other)
    assert b.metric in own and all(isinstance(v, float) for v in own.values())
    if name == "fingerprint":
        assert own["similarity"] == pytest.approx(1.0) and own["matching_rate"] == 1.0 and own["l1"] == 0.0
        assert theirs["similarity"] < 1.0 and theirs["l1"] > 0
        assert b.state["boundary_gap"] <= b.state["boundary_gap_before"] + 1e-6  # moved towards the boundary
    else:
        assert own["deviation"] > 0 and 0.0 <= own["asr"] <= 1.0 and 0.0 <= theirs["asr"] <= 1.0
        assert b.state["delta"].abs().max() <= b.cfg.eps + 1e-6
    assert b.score(protected) == own  # deterministic


def test_suspects_count_an_attacks_innocent_control_as_innocent(tmp_path):
    """A robustness row whose source is not the watermarked model (the innocent control of an attack) is scored as
    an innocent model, so a baseline's or GuardVLA's claim on it counts as a false claim; rows whose model is gone are
    left out."""
    import json

    from guardvla.config import apply_overrides
    from guardvla.experiments.baselines import INNOCENT_ROLES, suspects
    from guardvla.run.presets import get_preset

    (tmp_path / "init").mkdir()
    (tmp_path / "init" / "config.json").write_text("{}")  # a starting checkpoint, for the plan's base role
    cfg = apply_overrides(get_preset("smoke"), [f"output_dir={tmp_path}", f"guard.init={tmp_path / 'init'}"])
    (tmp_path / "a").mkdir()
    (tmp_path / "c").mkdir()

    def row(name, source, ckpt):
        return {"name": name, "attack": "finetune", "source": source,
                "per_seed": [{"seed": 0, "checkpoint": str(ckpt), "sr": 1.0, "wic": 0.5, "decision": "COPY"}]}

    rob = tmp_path / "robustness.json"
    rob.write_text(json.dumps({"attacks": [{"name": "none", "attack": None}, row("ft", "watermarked", tmp_path / "a"),
                                           row("ft-clean", "heldout-clean-1", tmp_path / "c"),
                                           row("gone", "watermarked", tmp_path / "missing")]}))
    rows = {r["name"]: r for r in suspects(cfg, rob)}
    assert rows["ft"]["role"] == "attacked" and rows["ft-clean"]["role"] == "control"
    assert "control" in INNOCENT_ROLES and "attacked" not in INNOCENT_ROLES
    assert "gone" not in rows and "none" not in rows
    assert any(r["role"] == "watermarked" for r in rows.values())
