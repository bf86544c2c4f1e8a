"""The frontier study on the causal smoke run: a two-point sweep measures the released model and the innocent
control at each strength, resumes without measuring again, and its tables and figure come from the report."""

import json

import pytest

from guardvla.experiments import frontier


def test_a_short_frontier_measures_both_models_and_resumes(causal_smoke_demo, causal_smoke_cfg, tmp_path):
    sweeps = {"noise": frontier.Sweep("noise", "std", (0.01, 3.0), (), "weight noise")}
    out = tmp_path / "frontier.json"
    logs = []
    r = frontier.run(causal_smoke_cfg, out, ["noise"], 1, "test", progress=False, log=logs.append, sweeps=sweeps)
    pts = r["families"]["noise"]["points"]
    assert [p["strength"] for p in pts] == [0.01, 3.0]
    for p in pts:
        assert {"sr", "p_value", "wic", "decision", "control_sr", "control_p_value", "control_decision"} <= set(p)
        assert 0 <= p["p_value"] <= 1 and 0 <= p["control_p_value"] <= 1
        assert p["checkpoint"] != p["control_checkpoint"]
    assert json.loads(out.read_text())["families"]["noise"]["points"] == pts
    # weight noise at 3x each tensor's std destroys the policy: its SR cannot be the unattacked one
    assert pts[1]["sr"] < r["unattacked"]["0"]["sr"] or pts[1]["decision"] == "CRASHED"
    logs.clear()
    again = frontier.run(causal_smoke_cfg, out, ["noise"], 1, "test", progress=False, log=logs.append, sweeps=sweeps)
    assert again["families"]["noise"]["points"] == pts and not logs  # kept, nothing measured again
    assert "| noise | std=0.01 |" in frontier.table(again)
    digest = again["key_digest"]
    assert all(p["key"] == digest for p in pts) and list(again["keys"]) == [digest]
    # a report from before points named their key: migrated under its one key, its points kept, not redone
    old = json.loads(out.read_text())
    old["stamp"]["key_digest"] = "0123456789abcdef"
    for p in old["families"]["noise"]["points"]:
        del p["key"]
    del old["keys"], old["key_digest"]
    out.write_text(json.dumps(old))
    mixed = frontier.run(causal_smoke_cfg, out, ["noise"], 1, "test", progress=False, log=logs.append, sweeps=sweeps)
    assert not logs and [p["key"] for p in mixed["families"]["noise"]["points"]] == ["0123456789abcdef"] * 2
    assert set(mixed["keys"]) == {"0123456789abcdef", digest} and "`01234567`" in frontier.summary_table(mixed)
    assert frontier.summary_table(again).count("| noise |") == 1
    frontier.plot(again, tmp_path / "frontier.png")
    assert (tmp_path / "frontier.png").stat().st_size > 1000


def test_a_release_with_three_keys_reads_each_key_and_attacks_with_one(causal_smoke_demo, causal_smoke_cfg, tmp_path):
    """K = 1 and 3 keys per release on the causal smoke run: every key of a release gets its exact p-value from
    the same observations, the K = 3 release's keys are distinct secrets, the invariance attack with key 1 reads
    all three keys again, and the entries are kept on a second call."""
    from guardvla.experiments import multikey

    out = tmp_path / "frontier.json"
    frontier.run(causal_smoke_cfg, out, [], 1, "test", progress=False, log=lambda s: None)
    short = {"invariance": ("lambda_remove=1.0", "recipe.steps=4", "recipe.batch_size=4", "recipe.warmup_steps=1",
                            "recipe.save_every=2")}
    r = multikey.run(causal_smoke_cfg, out, (1, 3), ("invariance",), "test", progress=False, log=lambda s: None,
                     attack_options=short)
    one, three = r["multi_key"]
    assert (one["k"], len(one["per_key"]), three["k"], len(three["per_key"])) == (1, 1, 3, 3)
    assert len(set(three["secrets"])) == 3 and three["secrets"][0] == causal_smoke_cfg.guard.owner_secret
    for p in one["per_key"] + three["per_key"]:
        assert 0 <= p["p_value"] <= 1 and p["decision"] in ("COPY", "UNWATERMARKED", "CRASHED")
    (attack,) = r["adaptive_one_key"]
    assert attack["attacked_key"] == 1 and [o["key"] for o in attack["other_keys"]] == [2, 3]
    assert json.loads(out.read_text())["adaptive_one_key"] == r["adaptive_one_key"]
    logs = []
    again = multikey.run(causal_smoke_cfg, out, (1, 3), ("invariance",), "test", progress=False, log=logs.append,
                         attack_options=short)
    assert again["multi_key"] == r["multi_key"] and not logs
    assert "| 3 |" in multikey.table(again) and "| invariance" in multikey.one_key_table(again)


def test_a_per_key_budget_trains_every_model_of_the_run_k_times_longer(causal_smoke_cfg):
    """release_config: K = 3 on the per-key budget is a run of its own whose recipe is three times the preset's;
    K = 1 is the run itself on either budget; an unknown budget is refused by name."""
    import pytest

    from guardvla.config import GuardVLAError
    from guardvla.experiments import multikey

    r = causal_smoke_cfg.guard.recipe
    fixed, per_key = (multikey.release_config(causal_smoke_cfg, 3, 0.0, b) for b in ("fixed", "per-key"))
    assert fixed.guard.recipe == r and per_key.guard.recipe.steps == 3 * r.steps
    assert per_key.guard.recipe.save_every == 3 * r.save_every
    assert per_key.name == f"{fixed.name}-n{3 * r.steps}" and per_key.guard.owner_secrets == fixed.guard.owner_secrets
    assert multikey.release_config(causal_smoke_cfg, 1, None, "per-key") is causal_smoke_cfg
    with pytest.raises(GuardVLAError, match="unknown training budget 'double'"):
        multikey.release_config(causal_smoke_cfg, 3, None, "double")
    assert multikey.entry_at({"k": 3, "cross_fraction": 0.5}) == (3, 0.5, "fixed", ())


def test_keys_on_other_carriers_are_a_run_of_their_own(causal_smoke_cfg):
    """release_config with carriers: keys 2..K take them in turn, each secret names its own carrier (the owner's
    keeps the run's), the run is named by them, and entries with and without carriers are told apart."""
    from guardvla.experiments import multikey

    plain = multikey.release_config(causal_smoke_cfg, 5, 0.5)
    mixed = multikey.release_config(causal_smoke_cfg, 5, 0.5, carriers=["warp", "stegastamp"])
    g = mixed.guard
    assert g.imprint.extra_carriers == ("warp", "stegastamp", "warp", "stegastamp")
    assert g.owner_secrets == plain.guard.owner_secrets and mixed.name == f"{plain.name}-cstegastamp.warp"
    assert [g.carrier_of(s)[0] for s in g.owner_secrets] == [g.carrier, "warp", "stegastamp", "warp", "stegastamp"]
    assert g.carrier_of(g.owner_secret) == (g.carrier, g.carrier_config())
    assert plain.guard.carrier_of(plain.guard.owner_secrets[1])[0] == plain.guard.carrier
    assert multikey.entry_at({"k": 3, "cross_fraction": 0.5, "extra_carriers": ["warp", "stegastamp"]}) \
        == (3, 0.5, "fixed", ("warp", "stegastamp"))


@pytest.mark.parametrize("name", sorted(frontier.SWEEPS))
def test_every_sweep_point_is_a_valid_attack_config(name):
    """Each family's every strength, with its fixed options, is a config its attack accepts (a typo in a field
    name fails here, not an hour into a sweep)."""
    from guardvla.attacks import attack_config

    sweep = frontier.SWEEPS[name]
    assert len(sweep.strengths) >= 2 and sweep.about
    for strength in sweep.strengths:
        attack_config(sweep.kind, sweep.options(strength))
