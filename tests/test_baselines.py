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
