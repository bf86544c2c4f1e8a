"""The causal watermark (guard.imprint): the keyed head, the paired batches, training with it, the contrast."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from guardvla.config import ConfigError
from guardvla.runconfig.guard import CotrainConfig, GuardConfig, ImprintConfig


def test_keyed_head_depends_on_secret_and_seed_only():
    from guardvla.guard.imprint import keyed_head

    x = torch.randn(5, 16)
    a, b = keyed_head("010101", 0, 16, 8), keyed_head("010101", 0, 16, 8)
    assert torch.equal(a(x), b(x)) and not any(p.requires_grad for p in a.parameters())
    assert not torch.allclose(a(x), keyed_head("100110", 0, 16, 8)(x))
    assert not torch.allclose(a(x), keyed_head("010101", 1, 16, 8)(x))


def test_imprint_transform_pairs_each_frame_with_and_without_the_secret():
    from guardvla.carriers import carrier_config, create_carrier
    from guardvla.carriers.secrets import parse_message
    from guardvla.guard.imprint import IMPRINT_LABEL, ImprintTransform

    carrier = create_carrier("stego-residual", carrier_config("stego-residual"))
    g = torch.Generator().manual_seed(0)
    batch = {"images": torch.randint(0, 256, (8, 2, 3, 32, 32), dtype=torch.uint8, generator=g),
             "actions": torch.randn(8, 4, 7, generator=g), "instruction": [f"task {i}" for i in range(8)]}
    secret, other = parse_message("010101", 6), parse_message("111000", 6)
    out = ImprintTransform(carrier, secret, [other], [0, 1], other_fraction=0.0)(batch, g)
    assert out["images"].shape[0] == 8 and out[IMPRINT_LABEL].tolist() == [1.0] * 4 + [0.0] * 4
    assert out["instruction"] == batch["instruction"][:4] * 2
    assert torch.equal(out["actions"][:4], out["actions"][4:])
    assert torch.equal(out["images"][4:], batch["images"][:4])  # label 0: the same frames, clean
    assert not torch.equal(out["images"][:4], batch["images"][:4])  # label 1: they carry the secret
    expected = carrier.embed(batch["images"][:4, 0].permute(0, 2, 3, 1), "010101").permute(0, 3, 1, 2)
    assert torch.equal(out["images"][:4, 0], expected)
    with_other = ImprintTransform(carrier, secret, [other], [0, 1], other_fraction=1.0)(batch, g)
    expected = carrier.embed(batch["images"][:4, 0].permute(0, 2, 3, 1), "111000").permute(0, 3, 1, 2)
    assert torch.equal(with_other["images"][4:, 0], expected)


def test_each_extra_secret_is_marked_by_its_own_carrier():
    """extra_carriers: the pairs of an extra secret carry it through that secret's carrier, their label-0 copies
    with a secret the owner does not use through the same carrier, the owner's secret stays on the run's."""
    from guardvla.carriers import carrier_config, create_carrier
    from guardvla.carriers.secrets import parse_message
    from guardvla.guard.imprint import IMPRINT_HEAD, ImprintTransform

    residual = create_carrier("stego-residual", carrier_config("stego-residual"))
    warp = create_carrier("warp", carrier_config("warp"))
    g = torch.Generator().manual_seed(1)
    batch = {"images": torch.randint(0, 256, (16, 1, 3, 32, 32), dtype=torch.uint8, generator=g),
             "actions": torch.randn(16, 4, 7, generator=g)}
    owner, extra, other = (parse_message(s, 6) for s in ("010101", "001110", "111000"))
    out = ImprintTransform(residual, owner, [other], [0], other_fraction=1.0, extra=[extra], cross_fraction=0.0,
                           carriers=[warp])(batch, g)
    frames = batch["images"][:8, 0].permute(0, 2, 3, 1)
    which = out[IMPRINT_HEAD][:8].tolist()
    assert set(which) == {0, 1}
    for i, w in enumerate(which):
        carrier, secret = (residual, "010101") if w == 0 else (warp, "001110")
        assert torch.equal(out["images"][i, 0], carrier.embed(frames[i : i + 1], secret)[0].permute(2, 0, 1))
        assert torch.equal(out["images"][8 + i, 0], carrier.embed(frames[i : i + 1], "111000")[0].permute(2, 0, 1))
    with pytest.raises(ValueError, match="1 carriers for 2 extra secrets"):
        ImprintTransform(residual, owner, [other], [0], extra=[extra, other], carriers=[warp])


def test_extra_carriers_config_errors():
    with pytest.raises(ConfigError, match="one carrier per extra secret"):
        ImprintConfig(method="keyed-head", extra_secrets=("001110", "101100"), extra_carriers=("warp",))
    with pytest.raises(ConfigError, match="magic"):
        GuardConfig(imprint=ImprintConfig(method="keyed-head", extra_secrets=("001110",), extra_carriers=("magic",)))


def test_imprint_and_contrast_config_errors():
    with pytest.raises(ConfigError, match="method"):
        ImprintConfig(method="magic")
    with pytest.raises(ConfigError, match="contrast"):
        CotrainConfig(contrast=True, trigger_input="ordinary")


def test_keyed_head_training_records_its_objective_and_contrast_cotrains(smoke_cfg, tmp_path):
    """A keyed-head model trains with its objective recorded (a resumed run with another one is refused), the
    plain models of the plan are untouched, and co-training with the contrast adds the positive on plain frames."""
    from guardvla.config import GuardVLAError, apply_overrides
    from guardvla.stages.protect import protect
    from guardvla.stages.method import cotrain_key, key_dir, run_dir

    cfg = apply_overrides(dataclasses.replace(smoke_cfg, name="imprint"),
                          ["guard.imprint.method=keyed-head", "guard.plan.decoy=0", "guard.plan.other_owner="])
    protect(cfg, only=["watermarked", "clean-1", "noise-1"], progress=False)
    saved = json.loads((run_dir(cfg) / "models" / "watermarked" / "train_config.json").read_text())
    assert saved["objective"]["method"] == "keyed-head" and saved["objective"]["secret"] == cfg.guard.owner_secret
    assert "objective" not in json.loads((run_dir(cfg) / "models" / "clean-1" / "train_config.json").read_text())
    other = apply_overrides(cfg, ["guard.imprint.weight=2.0"])
    import shutil

    shutil.rmtree(run_dir(cfg) / "models" / "watermarked" / "final")
    with pytest.raises(GuardVLAError, match="objective"):
        protect(other, only=["watermarked"], progress=False)
    protect(cfg, only=["watermarked"], progress=False)

    ccfg = apply_overrides(cfg, ["guard.cotrain.contrast=true", "guard.cotrain.trigger_input=secret"])
    key = cotrain_key(ccfg, "watermarked", ["clean-1", "noise-1"], key_dir(ccfg), progress=False)
    assert key.meta["cotrain_record"]["models"] == 4  # positive, 2 negatives, positive on plain frames
    assert key.cotrain.contrast and key.meta["imprint"]["method"] == "keyed-head"


class _TinyVLA(torch.nn.Module):
    """Just the five calls the imprint objective makes, on 2 views of 3x4x4 frames."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.vision = torch.nn.Linear(48, 8)
        self.head = torch.nn.Linear(8, 6)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g))

    def encode_images(self, images, vision=None):
        return (vision or self.vision)(images.float().flatten(2))

    def projector(self, h):
        return h

    def run_llm(self, tokens, batch):
        return tokens.mean(1)

    def action_head(self, out):
        return self.head(out).view(-1, 2, 3)

    def task_loss(self, out, actions):
        return torch.nn.functional.l1_loss(self.action_head(out), actions.float())


class _Const(torch.nn.Module):
    def __init__(self, c):
        super().__init__()
        self.c = c

    def forward(self, x):
        return torch.full((x.shape[0], 1), self.c)


def test_imprint_objective_hinge_anchor_and_full_pairs():
    """The hinge stops at the margin, the anchor counts only the drift of V on frames without the secret, and
    'full' pairs keep every frame of the batch."""
    import copy

    from guardvla.carriers import carrier_config, create_carrier
    from guardvla.carriers.secrets import parse_message
    from guardvla.guard.imprint import IMPRINT_LABEL, ImprintTransform, imprint_objective

    g = torch.Generator().manual_seed(1)
    images = torch.rand(4, 2, 3, 4, 4, generator=g)
    batch = lambda: {"images": images.clone(), "actions": torch.randn(4, 2, 3, generator=torch.Generator().manual_seed(2)),
                     IMPRINT_LABEL: torch.tensor([1.0, 1.0, 0.0, 0.0])}  # noqa: E731
    model = _TinyVLA()
    task = imprint_objective(_Const(3.0), 0.0)(model, batch())
    hinge = imprint_objective(_Const(3.0), 1.0, margin=1.0)(model, batch())
    assert torch.isclose(hinge - task, torch.tensor(0.5 * (0.0 + 4.0)))  # label 1 past the margin, label 0 at 1 + 3
    bce = imprint_objective(_Const(3.0), 1.0)(model, batch())
    assert torch.isclose(bce - task, 0.5 * (F_softplus(-3.0) + F_softplus(3.0)))
    v0 = copy.deepcopy(model.vision)
    assert torch.isclose(imprint_objective(_Const(0.0), 0.0, anchor=1.0, anchor_vision=v0)(model, batch()), task)
    with pytest.raises(ValueError, match="anchor"):
        imprint_objective(_Const(0.0), 0.0, anchor=1.0)
    drifted = copy.deepcopy(model)
    with torch.no_grad():
        drifted.vision.weight.mul_(1.5)
    assert imprint_objective(_Const(0.0), 0.0, anchor=1.0, anchor_vision=v0)(drifted, batch()) > \
        imprint_objective(_Const(0.0), 0.0)(drifted, batch())
    secret_only = {**batch(), IMPRINT_LABEL: torch.ones(4)}  # every frame carries the secret: no anchor
    assert torch.isclose(imprint_objective(_Const(0.0), 0.0, anchor=1.0, anchor_vision=v0)(drifted, secret_only),
                         imprint_objective(_Const(0.0), 0.0)(drifted, {**batch(), IMPRINT_LABEL: torch.ones(4)}))
    everywhere = imprint_objective(_Const(0.0), 0.0, anchor=1.0, anchor_vision=v0, anchor_on="all")
    assert everywhere(drifted, {**batch(), IMPRINT_LABEL: torch.ones(4)}) > \
        imprint_objective(_Const(0.0), 0.0)(drifted, {**batch(), IMPRINT_LABEL: torch.ones(4)})

    carrier = create_carrier("stego-residual", carrier_config("stego-residual"))
    raw = {"images": torch.randint(0, 256, (6, 2, 3, 32, 32), dtype=torch.uint8, generator=g),
           "actions": torch.randn(6, 4, 7, generator=g)}
    out = ImprintTransform(carrier, parse_message("010101", 6), [], [0, 1], pairs="full")(raw, g)
    assert out["images"].shape[0] == 12 and torch.equal(out["images"][6:], raw["images"])
    with pytest.raises(ConfigError, match="pairs"):
        ImprintConfig(pairs="quarter")
    with pytest.raises(ConfigError, match="anchor_on"):
        ImprintConfig(anchor_on="secret")


def F_softplus(x: float) -> torch.Tensor:
    return torch.nn.functional.softplus(torch.tensor(x))


def test_several_secrets_each_pair_carries_one_read_by_its_own_head():
    """With extra secrets each secret-carrying frame carries one of them (named in IMPRINT_HEAD), its clean copy
    is labelled for the same head, and the objective reads each frame with the head it names."""
    from guardvla.carriers import carrier_config, create_carrier
    from guardvla.carriers.secrets import parse_message
    from guardvla.guard.imprint import IMPRINT_HEAD, IMPRINT_LABEL, ImprintTransform, imprint_objective

    carrier = create_carrier("stego-residual", carrier_config("stego-residual"))
    g = torch.Generator().manual_seed(3)
    raw = {"images": torch.randint(0, 256, (16, 2, 3, 32, 32), dtype=torch.uint8, generator=g),
           "actions": torch.randn(16, 4, 7, generator=g)}
    secrets = ["010101", "110011", "001110"]
    msgs = [parse_message(s, 6) for s in secrets]
    out = ImprintTransform(carrier, msgs[0], [], [0, 1], pairs="full", extra=msgs[1:])(raw, g)
    which = out[IMPRINT_HEAD]
    assert which.shape == (32,) and torch.equal(which[:16], which[16:]) and set(which.tolist()) == {0, 1, 2}
    for i in range(16):  # the marked copy carries the secret its head index names
        expected = carrier.embed(raw["images"][i : i + 1, 0].permute(0, 2, 3, 1), secrets[int(which[i])])
        assert torch.equal(out["images"][i, 0], expected.permute(0, 3, 1, 2)[0])
    assert IMPRINT_HEAD not in ImprintTransform(carrier, msgs[0], [], [0, 1])(raw, g)  # one secret: as before
    cross = ImprintTransform(carrier, msgs[0], [parse_message("111111", 6)], [0, 1], other_fraction=1.0,
                             pairs="full", extra=msgs[1:], cross_fraction=1.0)(raw, g)
    for i in range(16):  # every label-0 copy carries another of the owner's secrets than its pair's
        j = int(cross[IMPRINT_HEAD][i])
        negative = cross["images"][16 + i, 0].permute(1, 2, 0)[None]
        others = [carrier.embed(raw["images"][i : i + 1, 0].permute(0, 2, 3, 1), s) for s in secrets]
        assert [torch.equal(negative, o) for o in others].count(True) == 1 and not torch.equal(negative, others[j])

    model = _TinyVLA()
    batch = {"images": torch.rand(4, 2, 3, 4, 4, generator=g), "actions": torch.randn(4, 2, 3, generator=g),
             IMPRINT_LABEL: torch.tensor([1.0, 1.0, 0.0, 0.0]), IMPRINT_HEAD: torch.tensor([0, 1, 0, 1])}
    task = imprint_objective(_Const(0.0), 0.0)(model, {k: v for k, v in batch.items() if k != IMPRINT_HEAD})
    both = imprint_objective([_Const(3.0), _Const(-3.0)], 1.0)(model, dict(batch))
    # head 0 (logit 3) reads frames 0 and 2 (labels 1, 0); head 1 (logit -3) reads frames 1 and 3 (labels 1, 0)
    want = (F_softplus(-3.0) + F_softplus(3.0) + F_softplus(3.0) + F_softplus(-3.0)) / 4
    assert torch.isclose(both - task, want)
    with pytest.raises(ConfigError, match="extra_secrets"):
        ImprintConfig(extra_secrets=("0101x1",), method="keyed-head")
    with pytest.raises(ConfigError, match="extra_secrets"):
        ImprintConfig(extra_secrets=("110011",))  # no keyed head to carry them
    with pytest.raises(ConfigError, match="extra_secrets"):
        GuardConfig(owner_secret="010101", imprint=ImprintConfig(method="keyed-head", extra_secrets=("010101",)))
    with pytest.raises(ConfigError, match="extra_secrets"):
        GuardConfig(imprint=ImprintConfig(method="keyed-head", extra_secrets=("1100",)))


def test_several_keys_per_release_train_and_each_has_its_exact_test(smoke_cfg):
    """A model trained with extra secrets records each secret's imprint-key digest; every secret gets an
    exact-test section of its own (its own subspace), and an ownership key of its own through co-training with
    that secret; a secret it was not trained with gets none, and decoys keep clear of every owner secret."""
    import warnings

    from guardvla.config import apply_overrides
    from guardvla.guard.plan import DECOY_ROLES, decoy_secret
    from guardvla.run.pipeline import resolve_init
    from guardvla.stages.protect import protect
    from guardvla.stages.method import checkpoint, cotrain_key, evidence_section, run_dir

    # the run's drawn secret is not one of the extra secrets (a fixed owner's secret here: drawn, it could be)
    cfg = apply_overrides(dataclasses.replace(smoke_cfg, name="multikey"),
                          ["guard.owner_secret=010111", "guard.imprint.method=keyed-head", "guard.imprint.key=draw",
                           "guard.imprint.hidden=8", "guard.imprint.extra_secrets=110011,001110", "guard.plan.decoy=0"])
    protect(cfg, only=["watermarked", "clean-1"], progress=False)
    saved = json.loads((run_dir(cfg) / "models" / "watermarked" / "train_config.json").read_text())["objective"]
    assert [e["secret"] for e in saved["extra"]] == ["110011", "001110"] and len({saved["key"], *(e["key"] for e in saved["extra"])}) == 3
    init, _ = resolve_init(cfg, False)
    ckpt = checkpoint(cfg, "watermarked", init)
    specs = [evidence_section(cfg, s, init, ckpt) for s in cfg.guard.owner_secrets]
    assert all(s is not None for s in specs) and len({s["imprint_key"] for s in specs}) == 3
    assert [s["secret"] for s in specs] == list(cfg.guard.owner_secrets)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert evidence_section(cfg, "111111", init, ckpt) is None
    second = cotrain_key(cfg, "watermarked", ["clean-1"], run_dir(cfg) / "key-2", secret="110011", progress=False)
    assert second.meta["owner_secret"] == "110011" and second.evidence.spec == specs[1]  # a key of its own
    decoys = [decoy_secret(cfg.guard, r, i) for r in DECOY_ROLES for i in range(3)]
    assert all(sum(a != b for a, b in zip(d, s)) >= 2 for d in decoys for s in cfg.guard.owner_secrets)
