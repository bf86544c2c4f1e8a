"""The shipped base checkpoint: it loads, and the default preset still names it."""

from guardvla.models import from_pretrained
from guardvla.run.pipeline import base_name, shipped_base
from guardvla.run.presets import get_preset


def test_default_preset_uses_the_shipped_base():
    name = base_name(get_preset("default"))
    assert shipped_base(name) is not None, (
        f"the default preset's base configs now hash to {name!r}, which does not ship: retrain it with "
        "`guardvla base --preset default --retrain` and ship it under src/guardvla/assets/base/")


def test_shipped_base_loads():
    m = from_pretrained(shipped_base(base_name(get_preset("default"))) / "final")
    assert m.family == "oft-compact" and m.normalizer is not None
    assert 3e6 < m.num_parameters() < 4e6
