"""Post-release attacks (guardvla.attacks): the registry, and what each weight-space attack does to a model."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from guardvla.attacks import attack_config, available_attacks, create_attack, run_attack
from guardvla.attacks.base import AttackContext, linear_layers
from guardvla.config import ConfigError


@pytest.fixture
def model(smoke_cfg):
    from guardvla.models import create_model

    torch.manual_seed(0)
    return create_model(smoke_cfg.model, ["close the drawer", "press the button"])


def _weights(model):
    return {n: m.weight.detach().clone() for n, m in linear_layers(model).items()}


@pytest.mark.parametrize("name", ["quantize", "prune", "noise"])
def test_every_weight_space_attack_changes_every_linear_layer_and_keeps_shapes(name, model):
    before = _weights(model)
    out = create_attack(name, attack_config(name)).apply(model, AttackContext())
    after = _weights(out)
    assert before.keys() == after.keys() and len(before) > 5  # vision, projector, LLM and head layers
    assert all(after[k].shape == before[k].shape for k in before)
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert len(changed) == len(before)


def test_registry_lists_the_attacks_and_rejects_bad_names_and_options():
    assert {"quantize", "prune", "noise"} <= set(available_attacks())
    with pytest.raises(ConfigError, match="did you mean 'prune'"):
        create_attack("prun")
    with pytest.raises(ConfigError, match="did you mean 'bits'"):
        attack_config("quantize", ["nbits=4"])
    with pytest.raises(ConfigError, match="bits"):
        attack_config("quantize", ["bits=1"])
    assert attack_config("prune", ["sparsity=0.8"]).sparsity == 0.8


def test_quantize_reference_has_at_most_2_to_the_bits_levels_per_group():
    from guardvla.attacks.quantize.attack import fake_quantize

    g = torch.Generator().manual_seed(0)
    w = torch.randn(8, 70, generator=g)  # 70 columns: two full groups of 32 and one of 6
    for bits, sym in ((4, False), (4, True), (8, False)):
        q = fake_quantize(w, bits, 32, sym)
        assert q.shape == w.shape
        for s in range(0, 70, 32):
            for row in q[:, s : s + 32]:
                assert len(torch.unique(row)) <= 2**bits
        err = (q - w).abs().max()
        assert err <= (w.max() - w.min()) / (2**bits - 1)  # at most one step of the widest group
    assert (fake_quantize(w, 8, 32) - w).abs().mean() < (fake_quantize(w, 4, 32) - w).abs().mean()


def test_prune_reaches_its_global_sparsity(model):
    out = create_attack("prune", attack_config("prune", ["sparsity=0.5"])).apply(model, AttackContext())
    ws = torch.cat([m.weight.flatten() for m in linear_layers(out).values()])
    assert abs(float((ws == 0).float().mean()) - 0.5) < 0.01


def test_noise_is_seeded_and_relative(model):
    import copy

    a = create_attack("noise", attack_config("noise", ["std=0.1", "seed=3"]))
    m1, m2 = a.apply(copy.deepcopy(model), AttackContext()), a.apply(copy.deepcopy(model), AttackContext())
    w0, w1, w2 = _weights(model), _weights(m1), _weights(m2)
    assert all(torch.equal(w1[k], w2[k]) for k in w0)
    rel = [float((w1[k] - w0[k]).std() / w0[k].std()) for k in w0 if w0[k].numel() > 1000]
    assert all(0.07 < r < 0.13 for r in rel)


def test_run_attack_writes_the_checkpoint_and_its_record_and_reuses_it(model, tmp_path):
    from guardvla.models import from_pretrained

    model.save_pretrained(tmp_path / "src")
    attack = create_attack("quantize", attack_config("quantize", ["bits=8"]))
    rec = run_attack(attack, tmp_path / "src", tmp_path / "q8")
    saved = json.loads((tmp_path / "q8" / "attack.json").read_text())
    assert saved["kind"] == "quantize" and saved["config"]["bits"] == 8 and saved["layers"] > 5
    loaded = from_pretrained(tmp_path / "q8" / "final")
    expected = attack.apply(from_pretrained(tmp_path / "src"), AttackContext())
    assert all(torch.equal(a, b) for a, b in zip(_weights(loaded).values(), _weights(expected).values()))
    assert run_attack(attack, tmp_path / "src", tmp_path / "q8")["seconds"] == rec["seconds"]  # reused


def test_unavailable_names_a_missing_optional_dependency():
    import importlib.util

    torchao = create_attack("quantize", attack_config("quantize", ["backend=torchao"]))
    assert (torchao.unavailable() is None) == (importlib.util.find_spec("torchao") is not None)
    if torchao.unavailable():
        assert "pip install" in torchao.unavailable()
    assert create_attack("quantize").unavailable() is None


def test_quantize_through_torchao_when_installed(model):
    pytest.importorskip("torchao")
    import copy

    attack = create_attack("quantize", attack_config("quantize", ["backend=torchao"]))
    out = attack.apply(copy.deepcopy(model), AttackContext())
    assert 0 < attack.stats["torchao_layers"] <= attack.stats["layers"]
    for (name, m), o in zip(linear_layers(out).items(), linear_layers(model).values()):
        for s in range(0, m.in_features, 32):
            assert len(torch.unique(m.weight[0, s : s + 32])) <= 16, name
        assert (m.weight - o.weight).abs().max() <= (o.weight.max() - o.weight.min()) / 7


def test_quantize_through_bitsandbytes_matches_its_own_layers(model):
    """NF4 and FP4 (blocks of 64): each layer computes what bitsandbytes' Linear4bit computes with the original
    weight; INT8: at most 255 levels per row, within half a row-absmax step of the original."""
    bnb = pytest.importorskip("bitsandbytes")
    import copy

    with pytest.raises(ConfigError, match="must be 4 or 8"):
        attack_config("quantize", ["backend=bitsandbytes", "bits=3"])
    for quant_type in ("nf4", "fp4"):
        attack = create_attack("quantize", attack_config("quantize", ["backend=bitsandbytes", "group_size=64",
                                                                      f"quant_type={quant_type}"]))
        out = attack.apply(copy.deepcopy(model), AttackContext())
        (name, m), o = next(iter(linear_layers(out).items())), next(iter(linear_layers(model).values()))
        ref = bnb.nn.Linear4bit(o.in_features, o.out_features, bias=o.bias is not None, quant_type=quant_type,
                                compute_dtype=torch.float32)
        ref.weight = bnb.nn.Params4bit(o.weight.data.float().clone(), requires_grad=False, quant_type=quant_type,
                                       blocksize=64, compress_statistics=False)  # transformers' default: no double quant
        if o.bias is not None:
            ref.bias = torch.nn.Parameter(o.bias.data.float().clone())
        ref = ref.to("cpu")  # quantizes the weight, as loading a model onto its device does
        x = torch.randn(3, o.in_features)
        with torch.no_grad():
            want = ref(x)
            got = torch.nn.functional.linear(x, m.weight.float(), None if m.bias is None else m.bias.float())
        assert torch.allclose(got, want, atol=1e-4), name
        assert not torch.equal(m.weight, o.weight)
    attack = create_attack("quantize", attack_config("quantize", ["backend=bitsandbytes", "bits=8"]))
    out = attack.apply(copy.deepcopy(model), AttackContext())
    for m, o in zip(linear_layers(out).values(), linear_layers(model).values()):
        step = o.weight.abs().amax(1, keepdim=True) / 127
        assert ((m.weight - o.weight).abs() <= step / 2 + 2e-3 * o.weight.abs() + 1e-6).all()  # + fp16 rounding
        assert len(torch.unique(m.weight[0])) <= 255


def test_attack_cli(model, tmp_path, capsys):
    from guardvla.cli.main import main

    model.save_pretrained(tmp_path / "src")
    assert main(["attack", "--kind", "prune", "--checkpoint", str(tmp_path / "src"), "--out", str(tmp_path / "p"),
                 "--option", "sparsity=0.2", "--no-progress"]) == 0
    rec = json.loads((tmp_path / "p" / "attack.json").read_text())
    assert rec["config"]["sparsity"] == 0.2 and abs(rec["sparsity_reached"] - 0.2) < 0.01
    assert main(["attack", "--kind", "prun", "--checkpoint", str(tmp_path / "src"), "--out", str(tmp_path / "x")]) == 2
    assert "did you mean 'prune'" in capsys.readouterr().err


def test_finetune_attack_trains_from_the_source_on_clean_data(smoke_cfg, tiny_dataset, tmp_path):
    from guardvla.models import create_model, from_pretrained
    from guardvla.run.pipeline import backend_corpus

    src = create_model(smoke_cfg.model, backend_corpus("metaworld"))
    src.save_pretrained(tmp_path / "src")
    attack = create_attack("finetune", attack_config("finetune", ["recipe.steps=2", "recipe.batch_size=4",
                                                                  "recipe.warmup_steps=1", "recipe.save_every=2"]))
    with pytest.raises(Exception, match="run config"):
        run_attack(attack, tmp_path / "src", tmp_path / "bad")
    rec = run_attack(attack, tmp_path / "src", tmp_path / "ft", AttackContext(run=smoke_cfg))
    assert rec["steps"] == 2 and rec["dataset"] == str(tiny_dataset)
    before, after = _weights(from_pretrained(tmp_path / "src")), _weights(from_pretrained(tmp_path / "ft" / "final"))
    assert any(not torch.equal(before[k], after[k]) for k in before)


def test_one_view_finetune_leaves_a_model_that_reads_the_third_person_view_alone(smoke_cfg, tiny_dataset, tmp_path):
    from guardvla.models import create_model, from_pretrained
    from guardvla.run.pipeline import backend_corpus

    src = create_model(smoke_cfg.model, backend_corpus("metaworld"))
    src.save_pretrained(tmp_path / "src")
    attack = create_attack("finetune", attack_config("finetune", ["views=1", "recipe.steps=2", "recipe.batch_size=4",
                                                                  "recipe.warmup_steps=1", "recipe.save_every=2"]))
    rec = run_attack(attack, tmp_path / "src", tmp_path / "ft", AttackContext(run=smoke_cfg))
    one = from_pretrained(tmp_path / "ft" / "final").eval()
    assert rec["views"] == 1 and one.cfg.views == 1 and src.cfg.views == 2
    g = torch.Generator().manual_seed(0)
    size = smoke_cfg.model.image_size
    a = torch.randint(0, 256, (2, 2, 3, size, size), generator=g, dtype=torch.uint8)
    b = a.clone()
    b[:, 1] = torch.randint(0, 256, (2, 3, size, size), generator=g, dtype=torch.uint8)  # another wrist view
    with torch.no_grad():
        assert torch.equal(one.encode_images(a), one.encode_images(b))
        assert not torch.equal(src.eval().encode_images(a), src.encode_images(b))


def test_distill_attack_trains_a_lora_student_against_the_frozen_source(smoke_cfg, tiny_dataset, tmp_path):
    from guardvla.models import create_model, from_pretrained
    from guardvla.run.pipeline import backend_corpus

    create_model(smoke_cfg.model, backend_corpus("metaworld")).save_pretrained(tmp_path / "src")
    attack = create_attack("distill", attack_config("distill", ["recipe.steps=4", "recipe.batch_size=4",
                                                                "recipe.warmup_steps=1", "recipe.save_every=2"]))
    rec = run_attack(attack, tmp_path / "src", tmp_path / "d", AttackContext(run=smoke_cfg))
    assert rec["steps"] == 4 and rec["config"]["recipe"]["lora"]
    saved = json.loads((tmp_path / "d" / "work" / "train" / "train_config.json").read_text())
    assert saved["objective"]["attack"] == "distill" and saved["objective"]["distill_weight"] == 0.9
    before, after = _weights(from_pretrained(tmp_path / "src")), _weights(from_pretrained(tmp_path / "d" / "final"))
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("llm."))


def test_distill_extraction_starts_the_student_elsewhere_on_the_attackers_own_data(smoke_cfg, tmp_path):
    """student='scratch' starts from random weights (not the teacher's) and own_data trains on demonstrations
    from other initial states than the run's; a bad student is a one-line config error."""
    from guardvla.attacks.distill.attack import OWN_DATA_SEED
    from guardvla.models import create_model, from_pretrained
    from guardvla.run.pipeline import backend_corpus, ensure_dataset

    create_model(smoke_cfg.model, backend_corpus("metaworld")).save_pretrained(tmp_path / "src")
    opts = ["recipe.steps=2", "recipe.batch_size=4", "recipe.warmup_steps=1", "recipe.save_every=2", "recipe.lora=false",
            "student=scratch", "own_data=true", "distill_weight=1", "feature_weight=0"]
    rec = run_attack(create_attack("distill", attack_config("distill", opts)), tmp_path / "src", tmp_path / "x",
                     AttackContext(run=smoke_cfg))
    saved = json.loads((tmp_path / "x" / "work" / "train" / "train_config.json").read_text())
    assert saved["objective"]["student"] == "scratch" and saved["objective"]["own_data"] is True
    assert saved.get("init_from") in (None, "None", "")
    own = dataclasses.replace(smoke_cfg, data=dataclasses.replace(smoke_cfg.data, init_seed=OWN_DATA_SEED))
    assert rec["dataset"] == str(ensure_dataset(own, progress=False)) != str(ensure_dataset(smoke_cfg, progress=False))
    src, out = _weights(from_pretrained(tmp_path / "src")), _weights(from_pretrained(tmp_path / "x" / "final"))
    assert sum(torch.equal(src[k], out[k]) for k in src) < len(src) // 2  # not the teacher's weights, moved a bit
    with pytest.raises(ConfigError, match="student"):
        attack_config("distill", ["student=teacher"])


def test_step_schedule_decays_for_the_last_quarter():
    from guardvla.training.config import TrainConfig
    from guardvla.training.trainer import _lr_lambda

    f = _lr_lambda(TrainConfig(steps=100, warmup_steps=0, schedule="step", min_lr_ratio=0.1))
    assert f(0) == f(74) == 1.0 and f(75) == f(99) == 0.1


def _key_for(model, secret="010101"):
    from guardvla.carriers import carrier_config
    from guardvla.runconfig.guard import CotrainConfig
    from guardvla.guard.key import OwnershipKey
    from guardvla.models.base import architecture
    from guardvla.guard.trigger import build_trigger_modules

    cc = CotrainConfig(head_hidden=16)
    p_t, h_c = build_trigger_modules(model, cc)
    meta = {"owner_secret": secret, "carrier": "stego-residual",
            "carrier_config": carrier_config("stego-residual").to_dict(), "views": ["image_third", "image_wrist"],
            "cotrain": cc.to_dict(), "architecture": architecture(model)}
    return OwnershipKey(meta, p_t, h_c)


def test_adaptive_attack_pushes_the_frozen_detector_down(smoke_cfg, tiny_dataset, tmp_path):
    """With the owner's P_t and H_c frozen, a strong removal weight lowers their score on the attacked model."""
    import copy

    from guardvla.attacks.adaptive.attack import TRIGGER_ROW, TriggerHalf
    from guardvla.guard.trigger import dataset_frames, trigger_scores, with_secret
    from guardvla.models import create_model, from_pretrained
    from guardvla.run.pipeline import backend_corpus

    src = create_model(smoke_cfg.model, backend_corpus("metaworld"))
    src.save_pretrained(tmp_path / "src")
    key = _key_for(src)
    frozen = copy.deepcopy(key.head.state_dict())
    with pytest.raises(Exception, match="key"):
        run_attack(create_attack("adaptive"), tmp_path / "src", tmp_path / "nokey", AttackContext(run=smoke_cfg))
    opts = ["lambda_remove=50", "recipe.steps=6", "recipe.batch_size=8", "recipe.warmup_steps=1",
            "recipe.save_every=3", "recipe.lr=3e-3"]
    rec = run_attack(create_attack("adaptive", attack_config("adaptive", opts)), tmp_path / "src", tmp_path / "a",
                     AttackContext(run=smoke_cfg, key=key))
    assert rec["steps"] == 6 and rec["secret_embedded"]
    assert all(torch.equal(v, frozen[k]) for k, v in key.head.state_dict().items())  # H_c stays frozen
    again = run_attack(create_attack("adaptive", attack_config("adaptive", opts)), tmp_path / "src", tmp_path / "a",
                       AttackContext(run=smoke_cfg, key=key))
    assert again == rec  # the same key: reused; against another key it is not (nor for key-blind attacks)
    from guardvla.attacks.base import attack_record

    other, resecret = _key_for(src), copy.deepcopy(key)
    resecret.meta["owner_secret"] = "111000"
    adaptive, finetune = create_attack("adaptive"), create_attack("finetune")
    assert attack_record(adaptive, tmp_path / "src", key) != attack_record(adaptive, tmp_path / "src", other)
    assert attack_record(adaptive, tmp_path / "src", key) != attack_record(adaptive, tmp_path / "src", resecret)
    key.save(tmp_path / "key")  # a saved key: its trigger digest
    assert attack_record(adaptive, tmp_path / "src", key)["key"] == key.trigger_digest
    assert attack_record(finetune, tmp_path / "src", key) == attack_record(finetune, tmp_path / "src", other)
    carrier = key.carrier()
    frames = with_secret(dataset_frames(tiny_dataset, 16, 0, smoke_cfg.model.chunk_size),
                         lambda x: carrier.embed(x, "010101"), [0, 1])
    before = trigger_scores(from_pretrained(tmp_path / "src"), key.projector, key.head, frames).mean()
    after = trigger_scores(from_pretrained(tmp_path / "a" / "final"), key.projector, key.head, frames).mean()
    assert after < before

    out = TriggerHalf(lambda x: carrier.embed(x, "010101"), [0])({"images": frames.images[:4].clone()})
    assert out[TRIGGER_ROW].tolist() == [False, False, True, True]
    assert torch.equal(out["images"][:2], frames.images[:2]) and not torch.equal(out["images"][2:], frames.images[2:])


def test_surrogate_attack_builds_its_own_detector_and_suppresses_it(smoke_cfg, tiny_dataset, tmp_path):
    from guardvla.run.pipeline import resolve_init

    start, _ = resolve_init(smoke_cfg, False)
    tiny = ["recipe.batch_size=4", "recipe.warmup_steps=1", "recipe.save_every=2", "recipe.steps=2"]
    opts = ["negatives=1", "negative_recipe.steps=2", "negative_recipe.batch_size=4", "negative_recipe.warmup_steps=1",
            "negative_recipe.save_every=2", "cotrain.steps=4", "cotrain.frames=16", "cotrain.batch_size=4",
            "cotrain.head_hidden=16", "lambda_remove=1"] + tiny
    rec = run_attack(create_attack("surrogate", attack_config("surrogate", opts)), start, tmp_path / "s",
                     AttackContext(run=smoke_cfg))
    assert rec["steps"] == 2 and 0 <= rec["surrogate_p_released"] <= 1
    assert (tmp_path / "s" / "work" / "negative-1" / "final").is_dir()
    # the attacker's detector, not kept, is made again from the folder exactly (benchmarks/surrogate_check.py)
    from guardvla.experiments.surrogate import check_seed

    r = check_seed({"seed": 0, "checkpoint": str(tmp_path / "s" / "final"), "wic": 0.5, "decision": "-"}, 8)
    assert r["remade_exactly"] and r["frames"] == 8
    assert set(r["surrogate_scores"]) == {"released", "attacked", "attacker-clean-1"}
    with pytest.raises(ConfigError, match="ordinary"):
        attack_config("surrogate", ["cotrain.trigger_input=secret"])


def _robustness_bench():
    from guardvla.experiments import robustness

    return robustness


def test_every_robustness_row_names_a_registered_attack_with_valid_options():
    bench = _robustness_bench()
    kinds = set()
    for name, row in bench.ROWS.items():
        assert row.what, name
        if row.kind is not None:
            attack_config(row.kind, list(row.options) + ["seed=2"])  # raises on an unknown field or a bad value
            kinds.add(row.kind)
        for other in (row.control_of, row.same_models):  # rows it refers to exist and attack the same way
            assert other is None or (other in bench.ROWS and bench.ROWS[other].kind == row.kind), name
        if row.control_of:  # a control: the same attack on an innocent model, verified the same way
            ctl = bench.ROWS[row.control_of]
            assert row.source != "watermarked" and ctl.source == "watermarked", name
            assert row.owner_attack() == ctl.owner_attack(), name  # snapshots aside
            assert (row.base_suite, row.key, row.null_attack) == (ctl.base_suite, ctl.key, ctl.null_attack), name
        if row.same_models:
            assert bench.ROWS[row.same_models].source == row.source, name
        if row.null_attack:  # the owner's attack is the row's, snapshots aside, and changes the input
            kind, options = row.owner_attack()
            assert kind == row.kind and "views=1" in options and not any("snapshot" in o for o in options)
    assert kinds == set(available_attacks())  # every attack has a row
    assert set(bench.DEFAULT_ROWS) <= set(bench.ROWS) and len(set(bench.DEFAULT_ROWS)) == len(bench.DEFAULT_ROWS)
    at = {r: i for i, r in enumerate(bench.DEFAULT_ROWS)}
    for r in bench.DEFAULT_ROWS:  # a family one after the other: a stopped run leaves whole families to keep
        where = sorted(at[m] for m in bench.family(r) if m in at)
        assert where == list(range(where[0], where[-1] + 1)), r
    from guardvla.config import apply_overrides
    from guardvla.run.presets import get_preset

    for name, row in bench.ROWS.items():
        if row.key:
            assert row.key in bench.KEY_VARIANTS and row.same_models, name  # it verifies models another row attacked
    from guardvla.stages.demo import cotrain_negatives

    cfg = get_preset("default")
    controls = {row.source for row in bench.ROWS.values() if row.control_of}
    for label, v in bench.KEY_VARIANTS.items():  # valid run settings and attacks; the controls' models unseen
        apply_overrides(cfg, list(v.overrides))
        assert set(v.hard_negatives) <= set(cotrain_negatives(cfg)) and not set(v.hard_negatives) & controls, label
        if v.hard_negatives:
            attack_config(v.hard_attack[0], list(v.hard_attack[1]) + ["seed=1"])


def test_robustness_report_keeps_rows_measured_under_the_same_key(smoke_demo, smoke_cfg, tmp_path, monkeypatch,
                                                                     capsys):
    """A rerun of the benchmark keeps the rows its report holds under the same key, settings, options and seeds,
    also when the attacked models are gone (a new machine). Under a retrained key of the same recipe (another
    CPU) it keeps the attack rows whose whole family (a row and its control) was measured under one earlier key,
    and measures the unattacked rows and split families again; another recipe, --rerun or other options are
    measured again, and a fine-tuning row measured beside a kept row 'none' still has its curve."""
    import json
    import shutil
    from pathlib import Path

    from guardvla.config import apply_overrides
    from guardvla.run.presets import get_preset

    bench = _robustness_bench()
    out = tmp_path / "r.json"
    cfg = apply_overrides(get_preset("smoke"), [f"output_dir={smoke_cfg.output_dir}", f"cache_dir={smoke_cfg.cache_dir}"])
    rows = ["none", "noise-0.05", "finetune-same", "finetune-same-clean"]
    options = ["finetune-same:recipe.steps=2", "finetune-same-clean:recipe.steps=2"]

    def run(*more):  # the covering null models' 1000-step fine-tunes are not under test: cover={}
        lines: list[str] = []
        rerun = "--rerun" in more
        only = more[more.index("--rows") + 1].split(",") if "--rows" in more else rows
        changed = [more[i + 1] for i, m in enumerate(more) if m == "--option"]
        bench.run(cfg, out, only, seeds=1, row_options=options + changed, rerun=rerun, cover={}, progress=False,
                  log=lines.append)
        return json.loads(out.read_text()), "\n".join(lines)

    def rewrite(change):
        report = json.loads(out.read_text())
        for a in report["attacks"]:
            change(a["name"], a["measured_under"])
        out.write_text(json.dumps(report))

    first, log = run()
    names = ["none", "finetune-same", "finetune-same-clean", "noise-0.05"]
    assert [r["name"] for r in first["attacks"]] == names and "kept" not in log
    assert [p["steps"] for p in first["curves"]["finetune-same"]] == [0, 2]
    digest = first["attacks"][0]["measured_under"]["key_digest"]
    assert set(first["keys"]) == {digest} and first["keys"][digest]["machine"]["cpu"]
    attacks = Path(smoke_cfg.output_dir) / "smoke" / "attacks"
    shutil.rmtree(attacks)  # the caches lost: the rows are kept, nothing is attacked or rolled out again
    second, log = run()
    assert all(f"[{r}] kept: {out} holds it under this key" in log for r in names) and not attacks.exists()
    assert second["attacks"] == first["attacks"] and second["curves"] == first["curves"]

    def retrained(name, stamp):  # earlier trainings of this recipe (other CPUs): the control under another one
        stamp.update(key_digest="earliest" if name == "finetune-same-clean" else "earlier", tau_wic=0.25)
    rewrite(retrained)
    third, log = run()
    assert "[noise-0.05] kept: " + f"{out} holds it under key earlier, an earlier training" in log
    assert not any(f"[{r}] kept" in log for r in ("none", "finetune-same", "finetune-same-clean"))
    rows = {a["name"]: a for a in third["attacks"]}
    assert rows["noise-0.05"]["measured_under"]["key_digest"] == "earlier"
    assert {rows[r]["measured_under"]["key_digest"] for r in ("none", "finetune-same", "finetune-same-clean")} \
        == {digest}
    assert third["curves"]["finetune-same"][0] == first["curves"]["finetune-same"][0]  # step 0: the new none
    assert set(third["keys"]) == {digest}  # the earlier key's record was not written by this (faked) report
    note = bench.table(json.loads(out.read_text())).splitlines()[-1]
    assert "Rows measured under 2 keys" in note and "key `earlier` (no record): `noise-0.05`" in note
    assert f"key `{digest}` (tau_wic " in note and "`none`, `finetune-same`, `finetune-same-clean`" in note
    rewrite(lambda name, stamp: stamp.update(key_digest="earlier"))  # a whole family under one earlier key
    fourth, log = run()
    assert all(f"[{r}] kept: {out} holds it under key earlier" in log
               for r in ("finetune-same", "finetune-same-clean", "noise-0.05")) and "[none] kept" not in log
    assert fourth["curves"]["finetune-same"] == third["curves"]["finetune-same"]  # the kept row's own curve
    _, log = run("--rows", "finetune-same", "--rerun")  # its control, held under the earlier key, comes along
    assert "[finetune-same-clean] {" in log and "[finetune-same] {" in log
    fifth = {a["name"]: a["measured_under"]["key_digest"] for a in json.loads(out.read_text())["attacks"]}
    assert fifth == {"none": digest, "finetune-same": digest, "finetune-same-clean": digest, "noise-0.05": "earlier"}
    rewrite(lambda name, stamp: stamp.update(tau_wic=0.25) if name == "finetune-same" else None)
    _, log = run()  # the same trigger modules calibrated otherwise: not this key's row
    assert "[finetune-same-clean] kept" in log and "[finetune-same] kept" not in log
    rewrite(lambda name, stamp: stamp.update(recipe="another recipe") if name == "noise-0.05" else None)
    _, log = run()
    assert "[none] kept" in log and "[noise-0.05] kept" not in log  # another recipe: measured again
    _, log = run("--option", "noise-0.05:std=0.02")  # another option: that row is measured again
    assert "[none] kept" in log and "[noise-0.05] kept" not in log
    _, log = run("--rerun")
    assert "kept" not in log and (attacks / "none-s0").is_dir()


def test_a_finished_attack_is_reused_until_its_source_is_retrained(model, tmp_path):
    """Same attack, same source weights: reused; the source rewritten in place: attacked again; a record from
    before source_weights was recorded: reused."""
    import json

    model.save_pretrained(tmp_path / "src")
    attack = create_attack("noise", attack_config("noise", ["std=0.01"]))
    first = run_attack(attack, tmp_path / "src", tmp_path / "n")
    (tmp_path / "n" / "observed").mkdir()  # rollouts of the attacked model, cached beside it
    assert run_attack(attack, tmp_path / "src", tmp_path / "n") == first
    assert (tmp_path / "n" / "observed").is_dir()
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    model.save_pretrained(tmp_path / "src")
    second = run_attack(attack, tmp_path / "src", tmp_path / "n")
    assert second["source_weights"] != first["source_weights"]
    assert not (tmp_path / "n" / "observed").exists()  # they were the replaced model's
    old = json.loads((tmp_path / "n" / "attack.json").read_text())
    del old["source_weights"]
    (tmp_path / "n" / "attack.json").write_text(json.dumps(old))
    assert run_attack(attack, tmp_path / "src", tmp_path / "n") == old


def test_invariance_attack_pulls_the_features_with_and_without_the_secret_together(smoke_cfg, tiny_dataset,
                                                                                  tmp_path):
    """The attack aimed at the exact test: after it, V responds less to the secret than before (what the test
    reads), measured on held frames."""
    import torch

    from guardvla.attacks.invariance.attack import SECRET_ROW, SecretPairs, phi
    from guardvla.models import create_model, from_pretrained
    from guardvla.run.pipeline import backend_corpus

    torch.manual_seed(0)
    model = create_model(smoke_cfg.model, backend_corpus("metaworld"))
    src = tmp_path / "src"
    model.save_pretrained(src)
    key = _key_for(model)
    carrier, secret = key.carrier(), key.meta["owner_secret"]
    pairs = SecretPairs(lambda x: carrier.embed(x, secret), [0, 1])
    batch = {"images": torch.randint(0, 255, (3, 2, 3, 64, 64), dtype=torch.uint8), "actions": torch.zeros(3, 8, 7),
             "instruction": ["a", "b", "c"]}
    out = pairs(batch)
    assert out["images"].shape[0] == 6 and out[SECRET_ROW].tolist() == [False] * 3 + [True] * 3
    assert out["instruction"] == ["a", "b", "c"] * 2 and torch.equal(out["images"][:3], batch["images"])

    def response(model):
        with torch.no_grad():
            x = out["images"]
            h = model.encode_images(x)
            return float((phi(h[3:]) - phi(h[:3])).pow(2).mean())

    before = response(from_pretrained(src))
    opts = ["lambda_remove=50", "recipe.steps=30", "recipe.warmup_steps=2", "recipe.batch_size=4"]
    rec = run_attack(create_attack("invariance", attack_config("invariance", opts)), src, tmp_path / "inv",
                     AttackContext(run=smoke_cfg, key=key))
    assert rec["steps"] == 30
    assert response(from_pretrained(tmp_path / "inv" / "final")) < before


def test_lowpass_keeps_each_first_layer_kernels_sum_and_smooths_it(model):
    from guardvla.attacks.lowpass.attack import first_convs

    before = [c.weight.detach().clone() for c in first_convs(model.vision)]
    out = create_attack("lowpass", attack_config("lowpass", ["sigma=1"])).apply(model, AttackContext())
    after = [c.weight.detach() for c in first_convs(out.vision)]
    assert len(before) == 1 and all(a.shape == b.shape for a, b in zip(after, before))
    for a, b in zip(after, before):
        assert torch.allclose(a.sum((2, 3)), b.sum((2, 3)), atol=1e-5)
        rough = lambda w: (w[..., 1:, :] - w[..., :-1, :]).abs().mean() + (w[..., 1:] - w[..., :-1]).abs().mean()
        assert rough(a) < 0.8 * rough(b)


def test_the_invariance_attacks_guesses_embed_what_the_attacker_can_know():
    from guardvla.attacks.invariance.attack import GuessedEmbed
    from guardvla.carriers import carrier_config, create_carrier
    from guardvla.run.presets import PAPER_SECRET

    frames = torch.randint(0, 256, (2, 32, 32, 3), generator=torch.Generator().manual_seed(0), dtype=torch.uint8)
    cfg = carrier_config("stego-residual", amplitude=8.0)
    paper = GuessedEmbed("stego-residual", cfg, "paper", 0)
    assert torch.equal(paper(frames), create_carrier("stego-residual", cfg).embed(frames, PAPER_SECRET))
    one = GuessedEmbed("stego-residual", cfg, "random", 1)
    assert one.pair[0] > 2**64 and torch.equal(one(frames), one(frames))  # one fixed guess of 128 bits
    generic = GuessedEmbed("stego-residual", cfg, "generic", 1)
    assert not torch.equal(generic(frames), generic(frames))  # a fresh key and message every batch
    with pytest.raises(ConfigError, match="secret"):
        attack_config("invariance", ["secret=mine"])
