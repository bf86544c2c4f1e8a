"""The GuardVLA method: plan, thresholds, co-training, the ownership key, and the demo end to end (smoke)."""

from __future__ import annotations

import copy
import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from guardvla.config import ConfigError, GuardVLAError
from guardvla.runconfig.guard import CotrainConfig, GuardConfig, PlanConfig
from guardvla.guard import thresholds as T
from guardvla.guard.verdict import COPY, CRASHED, INCONCLUSIVE, UNWATERMARKED, decide
from guardvla.guard.verify import NO_EXACT_TEST
from guardvla.guard.plan import model_plan


def test_plan_roles_and_distinct_seeds():
    g = GuardConfig(plan=PlanConfig(clean=3, noise=2, heldout_watermarked=True, placebo=True))
    plan = model_plan(g, run_seed=0)
    names = [m.name for m in plan]
    assert names[:3] == ["watermarked", "clean-1", "clean-2"] and "base" in names and "placebo" in names
    trained = [m.seed for m in plan if m.trained]
    assert len(set(trained)) == len(trained)
    # a model's seed depends only on its role and index, so growing the plan never retrains existing models
    small = {m.name: m.seed for m in model_plan(GuardConfig(), run_seed=0)}
    assert all(small[m.name] == m.seed for m in plan if m.name in small)
    other = next(m for m in plan if m.role == "other-owner")
    assert other.mode == "owner" and other.secret != g.owner_secret


def test_decoys_carry_distinct_secrets_far_from_both_owners():
    g = GuardConfig(plan=PlanConfig(decoy=2, null_decoy=2, heldout_decoy=1))
    plan = model_plan(g, run_seed=0)
    decoys = [m for m in plan if "decoy" in m.role]
    assert [m.role for m in decoys].count("decoy") == 2 and len(decoys) == 5
    secrets = [m.secret for m in decoys]
    assert len(set(secrets)) == 5 and all(m.mode == "owner" for m in decoys)
    for s in secrets:
        for owner in (g.owner_secret, g.plan.other_owner):
            assert sum(a != b for a, b in zip(s, owner)) >= 2
    # growing one role changes no other model's secret (cached models stay valid)
    grown = GuardConfig(plan=PlanConfig(decoy=4, null_decoy=2, heldout_decoy=1))
    by_name = {m.name: m.secret for m in model_plan(grown, 0)}
    assert all(by_name[m.name] == m.secret for m in decoys)
    with pytest.raises(ConfigError, match="too many decoys"):
        model_plan(GuardConfig(plan=PlanConfig(decoy=60)))


def test_guard_config_errors():
    with pytest.raises(ConfigError, match="other_owner must differ"):
        GuardConfig(owner_secret="010101", plan=PlanConfig(other_owner="010101"))
    with pytest.raises(ConfigError, match="lam_on"):
        CotrainConfig(lam_on="both")
    with pytest.raises(ConfigError, match="has no option 'amplitud'"):
        GuardConfig(carrier_key="", carrier_options=("amplitud=3",)).carrier_config()
    assert GuardConfig(carrier_key="", carrier_options=("amplitude=3",)).carrier_config().amplitude == 3.0
    with pytest.raises(GuardVLAError, match="not been drawn"):  # a drawn key is read from the run, never guessed
        GuardConfig().carrier_config()
    with pytest.raises(ConfigError, match="carrier_key"):
        GuardConfig(carrier_key="abc")  # a given key has at least 128 bits
    key = "ab" * 16
    assert GuardConfig(carrier_key=key).carrier_config().key == int(key, 16)


def test_calibration_attack_errors_name_the_option_in_use(tmp_path):
    """An owner's attack on null models (--null-attack) and one on co-training negatives (the robustness
    benchmark's folder) are refused before anything is trained, each message naming its own source."""
    from guardvla.config import apply_overrides
    from guardvla.stages.method import calibration_attack
    from guardvla.run.presets import get_preset

    cfg = apply_overrides(get_preset("smoke"), [f"output_dir={tmp_path}"])
    with pytest.raises(GuardVLAError, match="^--null-attack finetune with seed="):
        calibration_attack(cfg, "null-clean-1", 0, ("finetune", ["seed=3"]), None, False)
    with pytest.raises(GuardVLAError, match="^the attack for cotrain-attacks adaptive: an attack against the key"):
        calibration_attack(cfg, "noise-1", 0, ("adaptive", []), None, False, folder="cotrain-attacks")


def test_tau_sr_is_the_hoeffding_rule():
    assert T.tau_sr(0.4, 200, 0.05) == pytest.approx(0.4 + math.sqrt(math.log(20) / 400))
    # a model at the floor passes with probability <= delta: check by simulation
    rng = np.random.default_rng(0)
    tau = T.tau_sr(0.5, 100, 0.05)
    passed = (rng.binomial(100, 0.5, size=20000) / 100 >= tau).mean()
    assert passed <= 0.05
    assert T.sr_floor("relative", 0.2, 0.5, 0.9) == 0.45 and T.sr_floor("absolute", 0.2, 0.5, 0.9) == 0.2


def test_tau_wic_quantile_dkw_and_p_value():
    s = np.linspace(0, 1, 1001)
    r = T.tau_wic(s, 0.01, 0.05)
    assert r["tau_wic"] == pytest.approx(0.99) and r["n0"] == 1001
    assert r["dkw_epsilon"] == pytest.approx(math.sqrt(math.log(40) / 2002))
    assert r["false_claim_bound"] == pytest.approx(0.01 + r["dkw_epsilon"])
    assert T.rank_p_value(0.9, [0.1, 0.2, 0.95]) == pytest.approx(2 / 4)
    assert T.rank_p_value(0.99, [0.1, 0.2, 0.3]) == pytest.approx(1 / 4)
    assert decide(0.1, 0.5, wic=1.0, tau_wic=0.2) == CRASHED
    assert decide(0.9, 0.5, wic=0.1, tau_wic=0.2) == UNWATERMARKED
    assert decide(0.9, 0.5, wic=0.3, tau_wic=0.2) == COPY
    assert decide(0.9, 0.5) == INCONCLUSIVE  # nothing read
    with pytest.raises(GuardVLAError):
        T.tau_wic([], 0.01, 0.05)


def test_tau_wic_floor_only_raises_the_threshold():
    tiny = np.full(500, 2e-5)  # a detector so sure of its nulls that the quantile rule alone claims WIC 5e-4
    r = T.tau_wic(tiny, 0.01, 0.05, floor=0.5)
    assert r["tau_wic_quantile"] == pytest.approx(2e-5) and r["tau_wic"] == 0.5 and r["wic_floor"] == 0.5
    assert decide(0.9, 0.5, wic=5e-4, tau_wic=r["tau_wic"]) == UNWATERMARKED
    assert decide(0.9, 0.5, wic=5e-4, tau_wic=T.tau_wic(tiny, 0.01, 0.05)["tau_wic"]) == COPY
    s = np.linspace(0, 1, 1001)  # a floor below the quantile changes nothing
    assert T.tau_wic(s, 0.01, 0.05, floor=0.5)["tau_wic"] == pytest.approx(0.99)


def _tiny(seed):
    from guardvla.models import create_model
    from guardvla.run.presets import get_preset

    torch.manual_seed(seed)
    return create_model(get_preset("smoke").model, ["close the drawer", "press the button"])


def _frames(n=48):
    from guardvla.guard.trigger import Frames

    g = torch.Generator().manual_seed(0)
    return Frames(torch.randint(0, 256, (n, 2, 3, 64, 64), dtype=torch.uint8, generator=g),
                  torch.randn(n, 4, generator=g), ["close the drawer", "press the button"] * (n // 2))


def test_cotrain_separates_the_positive_and_the_key_round_trips(tmp_path):
    from guardvla.guard.key import OwnershipKey, load_key
    from guardvla.models.base import architecture
    from guardvla.guard.trigger import cotrain, trigger_scores

    pos, negs = _tiny(1), [(_tiny(2), "clean"), (_tiny(3), "noise")]
    frames = _frames()
    cfg = CotrainConfig(steps=80, batch_size=16, frames=48, decay_after=60, head_hidden=32)
    p_t, h_c, rec = cotrain(pos, negs, frames, cfg, progress=False)
    assert rec["triplet_pairs"] == 1  # the paper's single (clean anchor, noise positive) pair
    s_pos = trigger_scores(pos, p_t, h_c, frames)
    s_neg = [trigger_scores(m, p_t, h_c, frames) for m, _ in negs]
    assert s_pos.mean() > 0.8 and max(s.mean() for s in s_neg) < 0.2
    # benign modules are back after the swap
    assert pos.projector is not p_t and pos.action_head is not h_c

    meta = {"owner_secret": "010101", "carrier": "stego-residual", "carrier_config": {"_type": "StegoResidualConfig"},
            "views": ["image_third"], "cotrain": cfg.to_dict(), "architecture": architecture(pos),
            "cotrain_models": {"positive": "a", "negatives": ["b", "c"]}, "thresholds": {}}
    key = OwnershipKey(meta, p_t, h_c)
    key.save(tmp_path / "key")
    back = load_key(tmp_path / "key")
    assert np.allclose(trigger_scores(pos, back.projector, back.head, frames), s_pos, atol=1e-6)
    back.check_compatible(pos)

    # a tampered file and a mismatched suspect are one-line errors
    kj = tmp_path / "key" / "key.json"
    kj.write_text(kj.read_text().replace("010101", "111111"))
    with pytest.raises(GuardVLAError, match="key.json does not match its checksum"):
        load_key(tmp_path / "key")
    from guardvla.models import create_model

    other = create_model(dataclasses.replace(pos.cfg, hidden_size=32), ["x"])
    with pytest.raises(GuardVLAError, match="hidden_size=32"):
        key.check_compatible(other)
    with pytest.raises(GuardVLAError, match="no ownership key"):
        load_key(tmp_path / "nothing")


def test_lambda_on_changes_the_objective():
    from guardvla.guard.trigger import cotrain

    pos, negs = _tiny(1), [(_tiny(2), "clean"), (_tiny(3), "noise")]
    frames = _frames(16)
    a = cotrain(pos, negs, frames, CotrainConfig(steps=1, batch_size=8, frames=16, lam=4.0), progress=False)[2]
    b = cotrain(pos, negs, frames, CotrainConfig(steps=1, batch_size=8, frames=16, lam=4.0, lam_on="cls"),
                progress=False)[2]
    ha, hb = a["history"][0], b["history"][0]
    assert ha["loss"] == pytest.approx(ha["l_cls"] + 4.0 * ha["l_tri"], rel=1e-5)
    assert hb["loss"] == pytest.approx(4.0 * hb["l_cls"] + hb["l_tri"], rel=1e-5)


def test_the_quick_main_job_separates_a_copy_from_innocents(tmp_path_factory):
    """The main job end to end on the quick preset (real training from the shipped task model, real Meta-World
    rollouts, secrets drawn for this run): the watermarked model is COPY at the exact test's alpha and no held-out
    clean model is (each is a false claim with probability at most alpha). The smoke preset trains too little to
    separate (its watermarked model's p is uniform); this is the test that the method works."""
    from guardvla.config import apply_overrides
    from guardvla.run.ownership import resolve_secrets
    from guardvla.run.presets import get_preset
    from guardvla.stages.demo import run_demo

    root = tmp_path_factory.mktemp("gv-quick")
    cfg = resolve_secrets(apply_overrides(get_preset("quick"), [f"output_dir={root / 'runs'}",
                                                               f"cache_dir={root / 'cache'}"]))
    rec = run_demo(cfg, progress=False)
    by = {m["name"]: m for m in rec["models"]}
    assert by["watermarked"]["decision"] == COPY and by["watermarked"]["p_value"] <= rec["alpha"], by["watermarked"]
    held = [m for m in rec["models"] if m["role"] == "heldout-clean"]
    assert len(held) == 2 and all(m["decision"] != COPY for m in held), held


def test_demo_smoke_end_to_end(smoke_demo, smoke_cfg, capsys, tmp_path):
    """The CI smoke test of the main job: every stage runs and writes its records (the separation: the quick
    preset's test above)."""
    import shutil
    from pathlib import Path

    from guardvla.guard.key import load_key

    rec = smoke_demo
    names = {r["name"] for r in rec["models"]}
    assert {"watermarked", "clean-1", "noise-1", "null-clean-1", "heldout-clean-1", "other-owner", "base"} <= names
    assert all(r["decision"] in (CRASHED, UNWATERMARKED, COPY) for r in rec["models"])
    out = Path(smoke_cfg.output_dir) / smoke_cfg.name
    key = load_key(out / "key")
    assert key.thresholds.null_models == ("null-clean-1", "null-noise-1")
    res = json.loads((out / "verify" / "watermarked" / "result.json").read_text())
    assert res["queries"] == 2 * 2 * 2  # tasks x episodes x steps_per_trial
    assert (out / "verify" / "watermarked" / "report.md").is_file() and (out / "verify" / "watermarked" / "scores.png").is_file()
    assert rec["other_owner_key"][0]["name"] == "other-owner"
    assert "decoy-1" in key.meta["cotrain_models"]["negatives"]

    # per-query scores are cached per key digest beside the observations, and equal a fresh scoring
    from guardvla.run.pipeline import resolve_init
    from guardvla.guard.verify import score
    from guardvla.stages.method import checkpoint, observed, scores

    init, _ = resolve_init(smoke_cfg, False)
    cached = out / "observed" / "clean-1" / f"scores-{key.trigger_digest}.npy"
    assert cached.is_file()
    fresh = score(checkpoint(smoke_cfg, "clean-1", init), key, observed(smoke_cfg, "clean-1", init))
    assert np.allclose(scores(smoke_cfg, "clean-1", key, init), fresh, atol=1e-6)

    # verify through the CLI, and a tampered key is a one-line error
    from guardvla.cli.main import main

    base = ["--preset", "smoke", "--set", f"output_dir={smoke_cfg.output_dir}", "--set", f"cache_dir={smoke_cfg.cache_dir}"]
    assert main(["verify", *base, "--suspect", str(out / "models" / "clean-1" / "final"), "--key", str(out / "key"),
                 "--out", str(out / "cli-verify"), "--format", "html"]) == 0
    assert (out / "cli-verify" / "report.html").is_file()
    from guardvla.ledger import Registry

    with Registry(Path(smoke_cfg.output_dir) / "registry.db") as reg:  # every CLI verification is logged
        assert reg.audits()[0]["suspect"].endswith("clean-1/final") and reg.audits()[0]["mode"] == "local"
    capsys.readouterr()
    tampered = shutil.copytree(out / "key", tmp_path / "key")  # the run's key stays intact for other tests
    (tampered / "classifier_head.safetensors").write_bytes(b"tampered")
    assert main(["verify", *base, "--suspect", str(out / "models" / "clean-1" / "final"), "--key", str(tampered)]) == 2
    err = capsys.readouterr().err.strip()
    assert "classifier_head.safetensors does not match its checksum" in err and err.count("\n") == 0


@pytest.mark.parametrize("module", ["head", "featurizer"])
def test_trigger_module_ablation_trains_and_scores(module):
    from guardvla.guard.trigger import cotrain, trigger_scores

    pos, negs = _tiny(1), [(_tiny(2), "clean"), (_tiny(3), "noise")]
    frames = _frames()
    cfg = CotrainConfig(steps=60, batch_size=16, frames=48, decay_after=50, head_hidden=32, trigger_module=module)
    vis_before = [p.clone() for p in pos.vision.parameters()]
    p_t, h_c, _ = cotrain(pos, negs, frames, cfg, progress=False)
    assert (p_t is None) == (module == "head")
    s_pos = trigger_scores(pos, p_t, h_c, frames, module=module)
    s_neg = [trigger_scores(m, p_t, h_c, frames, module=module) for m, _ in negs]
    assert s_pos.mean() > max(s.mean() for s in s_neg)
    assert pos.action_head is not h_c and pos.vision is not p_t  # benign modules back after the swap
    assert all(torch.equal(a, b) for a, b in zip(vis_before, pos.vision.parameters()))  # V stayed frozen


def test_a_linear_probe_tells_apart_what_differs_and_not_what_does_not():
    from guardvla.experiments.ablation import probe_accuracy

    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(400, 16, generator=g), torch.randn(400, 16, generator=g)
    assert probe_accuracy(a, b + 0.8 * torch.eye(16)[3]) > 0.6  # a shift along one direction: found
    assert probe_accuracy(a, b + 3.0 * torch.eye(16)[3]) > 0.9
    assert abs(probe_accuracy(a, b) - 0.5) < 0.1  # the same distribution: chance


def test_separability_measures_each_model_against_the_positive():
    """The head-only design's input: the same model twice is no shift and chance for the probe; another model
    shifts its states and the probe tells it apart."""
    from guardvla.experiments.ablation import head_inputs, separability, separability_table

    pos, other = _tiny(1), _tiny(2)
    frames = _frames(64)
    z = head_inputs(pos, frames, "mean")
    assert z.shape == (64, pos.cfg.hidden_size) and torch.allclose(z.mean(1), torch.zeros(64), atol=1e-4)
    r = separability({"w": pos, "same": copy.deepcopy(pos), "other": other}, "w", {"plain": frames}, "mean",
                     {"w": "watermarked", "same": "clean", "other": "noise"})
    same, diff = r["models"]["same"]["plain"], r["models"]["other"]["plain"]
    assert same["shift"] < 1e-4 and diff["shift"] > 0.1 and diff["probe"] > same["probe"]
    table = separability_table({"separability": r})
    assert "| other | noise |" in table and separability_table({}) is None


@pytest.mark.parametrize("module", ["projector", "head"])
def test_study_cotrains_and_scores_on_a_finished_run(smoke_demo, smoke_cfg, module):
    from guardvla.stages.study import cotrain_and_score, run_models_digest, study_context

    scored = ["watermarked", "clean-1", "heldout-clean-1"]
    ctx = study_context(smoke_cfg, scored, progress=False)
    assert ctx.negative_names and all(len(q) > 0 for q in ctx.queries.values())
    assert len(ctx.models_digest) == 16  # the models' weights: a resumed study re-runs what other models gave
    assert run_models_digest(smoke_cfg, scored) == ctx.models_digest  # known without loading the models
    r = cotrain_and_score(ctx, trigger_module=module, steps=3, lam=1.0)
    assert r["changes"] == {"trigger_module": module, "steps": 3, "lam": 1.0} and r["trainable_params"] > 0
    assert set(r["wic"]) == {"watermarked", "clean-1", "heldout-clean-1"}
    assert all(0.0 <= w <= 1.0 for w in r["wic"].values())


def test_a_study_with_ordinary_trigger_input_queries_without_the_secret(smoke_demo, smoke_cfg):
    """A study run with ``guard.cotrain.trigger_input=ordinary`` co-trains on plain frames and scores on the
    recorded observations as they are; the run's own key (trigger input 'secret') embeds the owner's secret."""
    from guardvla.config import apply_overrides
    from guardvla.stages.study import study_context

    marked = study_context(smoke_cfg, ["watermarked"], progress=False)
    plain = study_context(apply_overrides(smoke_cfg, ["guard.cotrain.trigger_input=ordinary"]), ["watermarked"],
                          progress=False)
    assert plain.models_digest == marked.models_digest
    assert torch.equal(plain.frames.images, plain.plain.images) and not torch.equal(marked.frames.images,
                                                                                    marked.plain.images)
    q_plain, q_marked = plain.queries["watermarked"].images, marked.queries["watermarked"].images
    assert q_plain.shape == q_marked.shape and not torch.equal(q_plain, q_marked)


def test_study_reruns_what_was_measured_on_other_models():
    """A study keeps a run only when it was measured on the same models (trainings differ across machines)."""
    from guardvla.stages.study import held

    report = {"runs": {"a": {"models": "d1", "wic": 1}, "b": {"models": "d0", "wic": 2}, "c": {"wic": 3}}}
    assert not held(report, "a", None)  # no digest yet (the models' demo is still to run): nothing moved
    assert held(report, "a", "d1") and not held(report, "z", "d1")
    assert not held(report, "b", "d1") and not held(report, "c", "d1")
    assert list(report["runs"]) == ["a"]
    assert report["earlier_models"] == {"d0": {"b": {"models": "d0", "wic": 2}}, "unrecorded": {"c": {"wic": 3}}}


def test_sensitivity_runs_the_default_configuration_once_per_seed():
    from guardvla.experiments.sensitivity import default_twin as twin

    defaults = {"lam": 2.0, "margin": 0.5, "message_bits": 6}
    runs = {"lam=2-s0": {"param": "lam", "value": 2.0, "seed": 0, "models": "d"},
            "lam=8-s0": {"param": "lam", "value": 8.0, "seed": 0, "models": "d"}}
    assert twin(runs, "margin", 0.5, 0, "d", defaults) == "lam=2-s0"
    assert twin(runs, "message_bits", 6.0, 0, "d", defaults) == "lam=2-s0"
    assert twin(runs, "margin", 1.0, 0, "d", defaults) is None  # not the default value
    assert twin(runs, "margin", 0.5, 1, "d", defaults) is None  # another seed
    assert twin(runs, "margin", 0.5, 0, "other", defaults) is None  # other models
    assert twin(runs, "lam_cls", 2.0, 0, "d", {**defaults, "lam_cls": None}) is None  # lambda on L_cls: not it


def test_sensitivity_puts_lambda_on_either_loss():
    from guardvla.experiments.sensitivity import changes_of
    from guardvla.runconfig.guard import CotrainConfig

    assert changes_of("lam", 16.0) == {"lam": 16.0, "lam_on": "triplet"}
    assert changes_of("lam_cls", 16.0) == {"lam": 16.0, "lam_on": "cls"}
    assert changes_of("margin", 0.25) == {"margin": 0.25}
    for param in ("lam", "lam_cls"):
        dataclasses.replace(CotrainConfig(), **changes_of(param, 4.0))  # fields the co-training config has


def test_sensitivity_summary_and_plot(tmp_path):
    """The sweep summary per value has mean, spread, min and max over seeds; the plot is drawn from it."""
    from guardvla.experiments import sensitivity as bench

    runs = {f"lam={v:g}-s{seed}": {"param": "lam", "value": v, "seed": seed,
                                   "wic": {n: w + seed / 10 for n, w in zip(bench.SCORED, (0.5, 0.1, 0.1, 0.2, 0.3))}}
            for v in (8.0, 0.5) for seed in (0, 1)}
    table = bench.summarize(runs)
    assert [r["value"] for r in table["lam"]] == [0.5, 8.0]  # sorted by value
    w = table["lam"][0]["wic"]["watermarked"]
    assert table["lam"][0]["seeds"] == 2 and (w["min"], w["max"]) == (0.5, 0.6)
    assert w["mean"] == pytest.approx(0.55) and w["std"] == pytest.approx(0.05)
    table["lam_cls"] = table["lam"]
    bench.plot(table, {"lam": 2.0, "lam_cls": None}, tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 1000


def test_demo_timings_keep_earlier_calls(tmp_path):
    """A demo called again on finished stages keeps the minutes of the call that made them."""
    from guardvla.stages.demo import finished_calls

    path = tmp_path / "demo.json"
    assert finished_calls(path) == []
    path.write_text(json.dumps({"timings": {"total_minutes": 21.0}}))  # written before calls were recorded
    assert finished_calls(path) == [{"total_minutes": 21.0}]
    path.write_text(json.dumps({"timings": {"total_minutes": 21.2},
                                "calls": [{"total_minutes": 21.0}, {"total_minutes": 0.2}]}))
    assert finished_calls(path) == [{"total_minutes": 21.0}, {"total_minutes": 0.2}]


def test_families_training_minutes(smoke_demo, smoke_cfg):
    """benchmarks/families.py reports what each training behind a demo cost, read from the trainings' own records
    (a family read back keeps the minutes of the run that trained it)."""
    from pathlib import Path

    from guardvla.experiments.families import training_minutes
    from guardvla.run.pipeline import base_name, task_name

    t = training_minutes(smoke_cfg)
    cache = Path(smoke_cfg.cache_dir)
    base = json.loads((cache / "base" / base_name(smoke_cfg) / "result.json").read_text())
    task = json.loads((cache / "task" / task_name(smoke_cfg) / "result.json").read_text())
    assert t["base"] == pytest.approx(base["minutes"]) and t["task_model"] == pytest.approx(task["minutes"])
    names = {r["name"] for r in smoke_demo["models"]} - {"base"}
    assert t["variant_count"] == len(names) and t["variants"] > 0 and t["shipped"] == []


def test_calibration_per_verification_suite(smoke_demo, smoke_cfg, tmp_path):
    """A key calibrated on another suite keeps its first thresholds and verifies on that suite with the new
    ones; verification on a suite it was never calibrated on says so in the record."""
    import shutil
    from pathlib import Path

    from guardvla.guard.key import load_key, suite_id
    from guardvla.run.pipeline import resolve_init
    from guardvla.guard.verify import verify
    from guardvla.stages.method import calibrate, checkpoint, suite_config

    out = Path(smoke_cfg.output_dir) / smoke_cfg.name
    key_path = shutil.copytree(out / "key", tmp_path / "key")
    main = load_key(key_path).thresholds
    assert main.suite == suite_id(smoke_cfg.env)
    th = calibrate(smoke_cfg, key_path, progress=False, suite_tasks=list(smoke_cfg.base.tasks))
    key = load_key(key_path)
    base = suite_config(smoke_cfg, smoke_cfg.base.tasks)
    assert th.suite == suite_id(base.env) != main.suite
    assert key.thresholds.tau_wic == main.tau_wic  # the first calibration stays the key's main one
    assert key.thresholds_for(suite_id(base.env)).n0 == 2 * 2 * len(base.env.tasks) * 2  # 2 nulls x queries
    assert any((out / "observed" / "null-clean-1").glob("suite-*/queries.npz"))

    init, _ = resolve_init(smoke_cfg, False)
    rec, _ = verify(checkpoint(smoke_cfg, "clean-1", init), key, base)
    rec = rec.to_dict()
    assert rec["tau_wic"] == th.tau_wic and rec["calibration_suite"] == rec["verification_suite"]
    assert [w for w in rec["warnings"] if w != NO_EXACT_TEST] == []
    other = suite_config(smoke_cfg, ["drawer-close"])
    rec, _ = verify(checkpoint(smoke_cfg, "clean-1", init), key, other)
    rec = rec.to_dict()
    assert rec["tau_wic"] == main.tau_wic and "not on the verification suite" in rec["warnings"][0]

    # co-training the same inputs again reuses the key as it is: its thresholds, every suite's, stay
    from guardvla.stages.demo import cotrain_negatives
    from guardvla.stages.method import cotrain_key

    again = cotrain_key(smoke_cfg, "watermarked", cotrain_negatives(smoke_cfg), key_path, progress=False)
    assert again.meta["suite_thresholds"] == key.meta["suite_thresholds"] and again.thresholds.tau_wic == main.tau_wic
    assert again.trigger_digest == key.trigger_digest


def test_cotrain_frames_from_the_base_suite_too(smoke_demo, smoke_cfg):
    """guard.cotrain.base_frames adds the base suite's scenes, their proprio normalised as the run's models do."""
    from guardvla.config import apply_overrides
    from guardvla.data import format as F
    from guardvla.data.loader import ChunkDataset
    from guardvla.data.normalize import Normalizer
    from guardvla.stages.method import cotrain_inputs
    from guardvla.run.pipeline import base_env_data, ensure_dataset

    cfg = apply_overrides(smoke_cfg, ["guard.cotrain.frames=16", "guard.cotrain.base_frames=8"])
    ds = ensure_dataset(cfg, progress=False)
    secret, plain = cotrain_inputs(cfg, ds, cfg.guard.owner_secret)
    assert len(plain.instructions) == 24 and plain.images.shape[0] == 24 == secret.images.shape[0]
    base = ChunkDataset(ensure_dataset(cfg, *base_env_data(cfg), progress=False))
    assert set(plain.instructions[16:]) <= set(base.instructions) and not set(plain.instructions[16:]) & set(plain.instructions[:16])
    raw = base.normalizer.proprio_std, base.normalizer.proprio_mean  # back to raw, then the run's statistics
    run = Normalizer.from_stats(F.load_stats(ds))
    i = next(j for j in range(len(base)) if torch.equal(torch.from_numpy(base.images[j]).permute(0, 3, 1, 2), plain.images[16]))
    expect = run.normalize_proprio(base.proprio[i] * (np.asarray(raw[0]) + 1e-6) + np.asarray(raw[1]))
    np.testing.assert_allclose(plain.proprio[16].numpy(), expect, atol=1e-4)
    with pytest.raises(ConfigError, match="base_frames"):
        apply_overrides(smoke_cfg, ["guard.cotrain.base_frames=-1"])


def test_calibrate_key_files_other_suites_beside_the_main_thresholds(smoke_demo, smoke_cfg, tmp_path):
    """Calibrating with a run config that names another suite (env.tasks=...) never replaces the key's main
    thresholds; a legacy key (no suite recorded) verifies with a warning; changed inputs change the co-training
    digest, so the key is trained again."""
    import shutil
    from pathlib import Path

    from guardvla.config import apply_overrides
    from guardvla.stages.demo import cotrain_negatives
    from guardvla.guard.key import load_key, suite_id
    from guardvla.run.pipeline import resolve_init
    from guardvla.guard.verify import verify
    from guardvla.stages.method import calibrate_key, checkpoint, cotrain_digest, observed

    out = Path(smoke_cfg.output_dir) / smoke_cfg.name
    key = load_key(shutil.copytree(out / "key", tmp_path / "key"))
    main = key.thresholds
    other = apply_overrides(smoke_cfg, ["base.enabled=false", "env.tasks=drawer-open"])
    refs = {"a": np.linspace(0, 0.5, 50), "b": np.linspace(0, 0.2, 50)}
    th = calibrate_key(key, refs, 8, 1.0, other)
    assert th.suite == suite_id(other.env) and key.thresholds == main
    assert load_key(key.path).meta["suite_thresholds"][suite_id(other.env)]["n0"] == 100

    init, _ = resolve_init(smoke_cfg, False)
    del key.meta["thresholds"]["suite"]  # as a key calibrated before suites were recorded
    rec, _ = verify(checkpoint(smoke_cfg, "clean-1", init), key, smoke_cfg, obs=observed(smoke_cfg, "clean-1", init))
    rec = rec.to_dict()
    assert rec["calibration_suite"] is None and "do not record the suite" in rec["warnings"][0]

    negs = cotrain_negatives(smoke_cfg)
    d = cotrain_digest(smoke_cfg, "watermarked", negs, smoke_cfg.guard.owner_secret, init)
    assert d == load_key(out / "key").meta["cotrain_inputs"]
    for change in (["guard.cotrain.steps=3"], ["guard.cotrain.base_frames=4"]):
        assert cotrain_digest(apply_overrides(smoke_cfg, change), "watermarked", negs, smoke_cfg.guard.owner_secret,
                              init) != d
    assert cotrain_digest(smoke_cfg, "watermarked", negs[:-1], smoke_cfg.guard.owner_secret, init) != d
    from guardvla.stages.method import negative_checkpoint  # a checkpoint folder as a negative: not an anchor

    folder = checkpoint(smoke_cfg, "null-clean-1", init)
    assert negative_checkpoint(smoke_cfg, "clean-1", init)[1] == "clean"
    assert negative_checkpoint(smoke_cfg, str(folder), init) == (folder, "noise")
    assert cotrain_digest(smoke_cfg, "watermarked", [*negs, str(folder)], smoke_cfg.guard.owner_secret, init) != d
    with pytest.raises(GuardVLAError, match="no checkpoint there"):
        negative_checkpoint(smoke_cfg, str(tmp_path / "nothing"), init)


def test_calibration_on_null_models_put_through_an_attack(smoke_demo, smoke_cfg, tmp_path):
    """--null-attack: the null models fine-tuned to one view give thresholds beside the main ones, and a one-view
    suspect verifies with them; before that calibration its record warns that the nulls read two views. An
    attack that leaves the views as they were gives covering thresholds: the strictest applies to two-view
    suspects."""
    import shutil
    from pathlib import Path

    from guardvla.attacks import AttackContext, attack_config, create_attack, run_attack
    from guardvla.config import GuardVLAError
    from guardvla.guard.key import load_key, suite_id
    from guardvla.run.pipeline import resolve_init
    from guardvla.guard.verify import verify
    from guardvla.stages.method import calibrate, checkpoint, run_dir

    out = Path(smoke_cfg.output_dir) / smoke_cfg.name
    key_path = shutil.copytree(out / "key", tmp_path / "key")
    main = load_key(key_path).thresholds
    tiny = ["views=1", "recipe.steps=2", "recipe.batch_size=4", "recipe.warmup_steps=1", "recipe.save_every=2"]
    init, _ = resolve_init(smoke_cfg, False)
    suspect = tmp_path / "one-view"
    run_attack(create_attack("finetune", attack_config("finetune", tiny + ["seed=7"])),
               checkpoint(smoke_cfg, "clean-1", init), suspect, AttackContext(run=smoke_cfg))
    rec, _ = verify(suspect / "final", load_key(key_path), smoke_cfg)
    rec = rec.to_dict()
    assert rec["suspect_views"] == 1 and rec["tau_wic"] == main.tau_wic
    assert any("read 2 camera view(s)" in w for w in rec["warnings"])

    th = calibrate(smoke_cfg, key_path, progress=False, null_attack=("finetune", tiny))
    key = load_key(key_path)
    cond = suite_id(smoke_cfg.env, 1)
    assert th.views == 1 and th.null_attack == {"kind": "finetune", "options": tiny} and th.suite == cond
    assert key.thresholds == main and key.meta["suite_thresholds"][cond]["tau_wic"] == th.tau_wic
    attacked = sorted(p.name for p in (run_dir(smoke_cfg) / "calibration-attacks").iterdir())
    assert len(attacked) == 2 and all(n.startswith(("null-clean-1-finetune-", "null-noise-1-finetune-")) for n in attacked)
    rec, _ = verify(suspect / "final", key, smoke_cfg)
    rec = rec.to_dict()
    assert rec["tau_wic"] == th.tau_wic and rec["verification_suite"] == cond
    assert [w for w in rec["warnings"] if w != NO_EXACT_TEST] == []
    rec, _ = verify(checkpoint(smoke_cfg, "clean-1", init), key, smoke_cfg)  # two views: the main thresholds
    rec = rec.to_dict()
    assert rec["tau_wic"] == main.tau_wic and rec["verification_suite"] == suite_id(smoke_cfg.env)

    # an attack that keeps the input: covering thresholds, which apply to every two-view suspect when stricter
    cover = calibrate(smoke_cfg, key_path, progress=False, null_attack=("noise", ["std=0.5"]))
    key = load_key(key_path)
    assert cover.suite == suite_id(smoke_cfg.env) and cover.null_attack == {"kind": "noise", "options": ["std=0.5"]}
    assert key.thresholds == main and key.covering(suite_id(smoke_cfg.env)) == [cover]
    assert len(list((run_dir(smoke_cfg) / "calibration-attacks").glob("null-*-noise-*"))) == 2
    rec, _ = verify(checkpoint(smoke_cfg, "clean-1", init), key, smoke_cfg)
    rec = rec.to_dict()
    assert rec["tau_wic"] == max(main.tau_wic, cover.tau_wic)
    assert rec["covering"] == [{"null_attack": cover.null_attack, "tau_wic": cover.tau_wic}]
    for tau, want in ((1e-6, main.tau_wic), (0.97, 0.97)):  # the strictest of the suite's own and the covering
        next(iter(key.meta["covering_thresholds"].values()))["tau_wic"] = tau
        rec, _ = verify(checkpoint(smoke_cfg, "clean-1", init), key, smoke_cfg)
        rec = rec.to_dict()
        assert rec["tau_wic"] == want and rec["verification_suite"] == suite_id(smoke_cfg.env)
    rec, _ = verify(suspect / "final", key, smoke_cfg)  # a one-view suspect: its own thresholds, not covering
    rec = rec.to_dict()
    assert rec["tau_wic"] == th.tau_wic
    with pytest.raises(GuardVLAError, match="seed"):
        calibrate(smoke_cfg, key_path, progress=False, null_attack=("finetune", tiny + ["seed=3"]))
    with pytest.raises(GuardVLAError, match="against the key"):
        calibrate(smoke_cfg, key_path, progress=False, null_attack=("adaptive", []))


def test_views_are_measured_and_thresholds_fall_back_by_suite(smoke_demo, smoke_cfg, tmp_path):
    """A suspect's views are measured from its vision call (a suspect that says one view but reads two is
    verified as reading two, with a warning); thresholds for '<suite>|views=N' fall back to the suite's, then
    to the main ones; a tau_wic with no room above it is flagged."""
    import copy
    from pathlib import Path

    from guardvla.attacks import AttackContext, attack_config, create_attack, run_attack
    from guardvla.audit.suspect import LocalSuspect, probe_views
    from guardvla.guard.key import load_key, suite_id
    from guardvla.run.pipeline import resolve_init
    from guardvla.guard.verify import thresholds_for_suspect
    from guardvla.stages.method import checkpoint
    from guardvla.models import from_pretrained

    init, _ = resolve_init(smoke_cfg, False)
    size = smoke_cfg.env.image_size
    two = from_pretrained(checkpoint(smoke_cfg, "clean-1", init))
    tiny = ["views=1", "recipe.steps=2", "recipe.batch_size=4", "recipe.warmup_steps=1", "recipe.save_every=2"]
    run_attack(create_attack("finetune", attack_config("finetune", tiny)), checkpoint(smoke_cfg, "clean-1", init),
               tmp_path / "one", AttackContext(run=smoke_cfg))
    assert probe_views(LocalSuspect(two), size) == (2, [])
    assert probe_views(LocalSuspect(from_pretrained(tmp_path / "one" / "final")), size) == (1, [])

    class Liar(LocalSuspect):
        def reads_views(self) -> int:
            return 1

    views, warn = probe_views(Liar(two), size)
    assert views == 2 and "says it reads 1" in warn[0]

    key = load_key(Path(smoke_cfg.output_dir) / smoke_cfg.name / "key")
    main, suite = key.thresholds, suite_id(smoke_cfg.env)
    assert key.thresholds_for(suite_id(smoke_cfg.env, 1)) == main
    key.meta["suite_thresholds"] = {suite: dict(main.to_dict(), tau_wic=0.995)}  # the suite's own entry, no views one
    assert key.thresholds_for(suite_id(smoke_cfg.env, 1)).tau_wic == 0.995
    cond, th, warn = thresholds_for_suspect(key, smoke_cfg, 1)
    assert cond == suite_id(smoke_cfg.env, 1) and th.tau_wic == 0.995
    assert any("read 2 camera view(s)" in w for w in warn) and any("cannot tell" in w for w in warn)
    assert thresholds_for_suspect(copy.deepcopy(load_key(key.path)), smoke_cfg, 2)[2] == []


def test_link_models_links_what_the_destination_lacks(tmp_path):
    """link_models symlinks the source run's model and observation folders (relative links), keeps what the
    destination has, and links only the names asked for."""
    import os
    from pathlib import Path

    from guardvla.runconfig import RunConfig
    from guardvla.stages.method import link_models, run_dir

    src, dst = RunConfig(name="a", output_dir=str(tmp_path)), RunConfig(name="b", output_dir=str(tmp_path))
    for sub, name in [("models", "clean-1"), ("models", "watermarked"), ("observed", "clean-1")]:
        (run_dir(src) / sub / name).mkdir(parents=True)
        (run_dir(src) / sub / name / "x").write_text(f"{sub}/{name}")
    (run_dir(dst) / "models" / "watermarked").mkdir(parents=True)  # the destination's own stays
    assert link_models(src, dst, names=["clean-1", "missing"]) == ["clean-1"]
    link = run_dir(dst) / "models" / "clean-1"
    assert link.is_symlink() and not Path(os.readlink(link)).is_absolute()
    assert (link / "x").read_text() == "models/clean-1" and (run_dir(dst) / "observed" / "clean-1" / "x").is_file()
    assert link_models(src, dst) == [] and not (run_dir(dst) / "models" / "watermarked").is_symlink()


def test_linked_models_are_reused_only_under_the_same_recipe(smoke_demo, smoke_cfg):
    """Models linked from another run (robustness --link-from) are reused by protect when the recipe is the
    same, and refused with an error naming the setting when it is not (never silently mixed)."""
    from guardvla.stages.protect import protect
    from guardvla.stages.method import link_models

    same = dataclasses.replace(smoke_cfg, name="smoke-linked")
    assert "clean-1" in link_models(smoke_cfg, same, names=["clean-1"], subs=("models",))
    rec = protect(same, only=["clean-1"], progress=False)
    assert rec["models"][0]["steps"] == smoke_cfg.guard.recipe.steps  # the finished result, not retrained
    other = dataclasses.replace(smoke_cfg, name="smoke-linked-lr",
                                guard=dataclasses.replace(smoke_cfg.guard, recipe=dataclasses.replace(
                                    smoke_cfg.guard.recipe, lr=smoke_cfg.guard.recipe.lr * 2)))
    link_models(smoke_cfg, other, names=["clean-1"], subs=("models",))
    with pytest.raises(GuardVLAError, match="other settings.*lr"):
        protect(other, only=["clean-1"], progress=False)


def test_a_loaded_key_builds_its_carrier_in_a_fresh_process(smoke_demo, smoke_cfg):
    """key.carrier() works before anything else imported the carrier's module (a script that only loads a key)."""
    import subprocess
    import sys
    from pathlib import Path

    key = Path(smoke_cfg.output_dir) / smoke_cfg.name / "key"
    code = f"from guardvla.guard.key import load_key; print(type(load_key({str(key)!r}).carrier()).__name__)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip()


def test_a_run_draws_its_secret_and_carrier_key_once_and_the_paper_preset_keeps_its_public_one(tmp_path):
    from guardvla.config import apply_overrides
    from guardvla.run.ownership import SECRETS_FILE, resolve_secrets, secret_strength
    from guardvla.run.presets import PAPER_SECRET, get_preset

    base = apply_overrides(get_preset("default"), [f"output_dir={tmp_path}"])
    with pytest.raises(GuardVLAError, match="no drawn secrets"):
        resolve_secrets(base, draw=False)
    a = resolve_secrets(base)
    g = a.guard
    assert g.drawn and len(g.owner_secret) == 6 and g.owner_secret != g.plan.other_owner
    assert len(g.carrier_key) == 32 and g.carrier_config().key == int(g.carrier_key, 16)
    assert resolve_secrets(base) == a and resolve_secrets(a) is a  # kept in the run, read back
    other = resolve_secrets(apply_overrides(base, ["name=another"]))
    assert other.guard.carrier_key != g.carrier_key  # every run its own
    (tmp_path / "default" / SECRETS_FILE).write_text('{"owner_secret": "01", "carrier_key": "zz"}')
    with pytest.raises(GuardVLAError, match="not a run's drawn secrets"):
        resolve_secrets(base)
    paper = get_preset("paper").guard
    assert paper.drawn and paper.owner_secret == PAPER_SECRET and paper.carrier_config().key == 0
    assert secret_strength(PAPER_SECRET, 0, True)["low_entropy"]
    assert not secret_strength(g.owner_secret, g.carrier_config().key, True, g.carrier_key)["low_entropy"]
    assert secret_strength(g.owner_secret, 1, True, g.carrier_key)["carrier_key_bits"] == 128


def test_verify_flags_a_key_whose_secret_anyone_could_embed():
    from types import SimpleNamespace

    from guardvla.guard.verify import secret_warnings

    public = SimpleNamespace(meta={"owner_secret": "010101", "carrier": "stego-residual",
                                   "carrier_config": {"key": 0}})
    (warning,) = secret_warnings(public)
    assert "guessable" in warning and "paper's public" in warning
    short = SimpleNamespace(meta={"owner_secret": "011100", "carrier": "stego-residual", "carrier_config": {"key": 7}})
    assert len(secret_warnings(short)) == 1
    drawn = SimpleNamespace(meta={"owner_secret": "011100", "carrier": "stego-residual",
                                  "secret_strength": {"carrier_key_bits": 128, "message_bits": 6,
                                                      "low_entropy": False}})
    assert secret_warnings(drawn) == []
