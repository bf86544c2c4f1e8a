"""Function-equivalence attacks (permute, rotate, widen) keep every action, and the aligned exact test still reads
their copies: the alignment is fitted on plain frames only, undoes the symmetry, and costs an untouched model
nothing."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from guardvla import constants as K
from guardvla.attacks import create_attack, run_attack
from guardvla.attacks.base import AttackContext
from guardvla.config import GuardVLAError
from guardvla.guard.align import fit_alignment, kinds_for
from guardvla.models import create_model, from_pretrained
from guardvla.models.config import ModelConfig

FAMILIES = [("oft-compact", "cnn"), ("adapter-compact", "cnn"), ("pi-compact", "siglip"), ("oft-compact", "fused-vit")]
APPLIES = {"permute": {"cnn", "fused-vit", "siglip"}, "rotate": {"fused-vit", "siglip"}, "widen": {"cnn", "fused-vit", "siglip"}}


def _model(family: str, vision: str, seed: int = 0):
    torch.manual_seed(seed)
    cfg = ModelConfig(family=family, vision=vision, image_size=64, vision_width=64, vision_layers=2, hidden_size=64,
                      num_layers=2, num_heads=2, intermediate_size=128, projector_hidden=64, head_hidden=64,
                      max_text_len=12, chunk_size=4, flow_steps=3)
    m = create_model(cfg, ["close the drawer"])
    with torch.no_grad():  # away from the initialisation: LayerNorm gains and biases that a fold must carry
        for p in m.vision.parameters():
            p.add_(torch.randn(p.shape) * 0.1)
    return m.eval()


def _batch(model, n: int = 6):
    g = torch.Generator().manual_seed(1)
    ids, mask = model.tokenizer(["close the drawer"] * n, model.cfg.max_text_len)
    return {"images": torch.randint(0, 256, (n, 2, 3, 64, 64), generator=g, dtype=torch.uint8),
            K.PROPRIO: torch.randn(n, K.PROPRIO_DIM, generator=g), "text_ids": ids, "text_mask": mask}


@pytest.mark.parametrize("family,vision", FAMILIES)
@pytest.mark.parametrize("name", sorted(APPLIES))
def test_a_function_equivalence_attack_keeps_every_action_and_changes_the_weights(family, vision, name, tmp_path):
    model = _model(family, vision)
    attack = create_attack(name)
    if vision not in APPLIES[name]:
        with pytest.raises(GuardVLAError):
            attack.apply(copy.deepcopy(model), AttackContext())
        return
    batch = _batch(model)
    with torch.no_grad():
        before, feats = model(batch), model.encode_images(batch["images"])
    model.save_pretrained(tmp_path / "src")
    run_attack(attack, tmp_path / "src", tmp_path / "out")
    out = from_pretrained(tmp_path / "out" / "final").eval()  # saved and loaded back, as a thief releases it
    with torch.no_grad():
        after, feats_after = out(batch), out.encode_images(batch["images"])
    assert (after - before).abs().max() <= 1e-4
    a, b = model.state_dict(), out.state_dict()
    changed = [k for k in a if k.startswith("vision.") and (k not in b or a[k].shape != b[k].shape
                                                              or not torch.allclose(a[k], b[k]))]
    assert len(changed) >= 4
    assert (feats_after[..., : feats.shape[-1]] - feats).abs().mean() > 0.1 * feats.abs().mean()  # V reads otherwise
    if name == "widen":
        assert feats_after.shape[-1] == 2 * feats.shape[-1]


@pytest.mark.parametrize("family,vision", FAMILIES)
def test_the_alignment_undoes_each_attack_and_keeps_an_untouched_model_as_it_is(family, vision):
    ref = _model(family, vision)
    tuned = copy.deepcopy(ref)
    with torch.no_grad():  # a fine-tune's drift
        for p in tuned.vision.parameters():
            p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(3)) * 0.02 * p.std().clamp_min(1e-3))
    images = torch.rand(24, 2, 3, 64, 64, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        f_ref, f_tuned = ref.encode_images(images), tuned.encode_images(images)
    kinds = kinds_for(vision)
    same = fit_alignment(f_tuned, f_ref, kinds)
    assert same.kind == "identity"
    for name in sorted(n for n, where in APPLIES.items() if vision in where):
        attacked = create_attack(name).apply(copy.deepcopy(tuned), AttackContext())
        with torch.no_grad():
            f_att = attacked.encode_images(images)
        al = fit_alignment(f_att, f_ref, kinds)
        assert al.kind != "identity", name
        # mapped back, the attacked copy's features are the untouched copy's (as far as the map's kind reaches)
        back = al.apply(f_att)
        assert (back - f_tuned.double()).abs().mean() <= 0.05 * f_tuned.abs().mean(), name
    with pytest.raises(GuardVLAError, match="fewer than"):
        fit_alignment(f_ref[..., :8], f_ref, kinds)


def test_the_alignment_reads_the_plain_frames_alone(causal_smoke_demo, causal_smoke_cfg, monkeypatch):
    """What fit_alignment sees is the same whatever the marked frames hold: the map cannot depend on the secret
    (nor on the key's subspace), so the null law stays exact."""
    from guardvla.audit.suspect import LocalSuspect
    from guardvla.guard import evidence as E
    from guardvla.guard.key import load_key
    from guardvla.guard.verify import Observed

    out = Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name
    ev = load_key(out / "key").evidence
    obs = Observed.load(out / "observed" / "watermarked")
    suspect = LocalSuspect(from_pretrained(out / "models" / "watermarked" / "final"))
    seen = []
    real = E.fit_alignment
    monkeypatch.setattr(E, "fit_alignment", lambda s, r, k: seen.append((s.clone(), r.clone())) or real(s, r, k))
    ev.measure(suspect, obs.images)
    monkeypatch.setattr(ev, "marked", lambda images: np.zeros_like(images))  # the secret's frames replaced
    ev.measure(suspect, obs.images)
    assert len(seen) == 2 and all(torch.equal(a, b) for a, b in zip(seen[0], seen[1]))


def test_a_permuted_or_widened_copy_keeps_its_exact_p_value(causal_smoke_demo, causal_smoke_cfg, tmp_path):
    from guardvla.guard.key import load_key
    from guardvla.guard.verify import verify

    out = Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name
    key = load_key(out / "key")
    src = out / "models" / "watermarked" / "final"
    plain = json.loads((out / "verify" / "watermarked" / "result.json").read_text())
    for name in ("permute", "widen"):
        run_attack(create_attack(name), src, tmp_path / name)
        res, _ = verify(tmp_path / name / "final", key, causal_smoke_cfg)
        res = res.to_dict()
        ev = res["evidence"]
        assert ev["alignment"]["kind"] == "permutation"
        assert res["decision"] == plain["decision"]
        if name == "permute":  # the same response re-read, and the trigger modules' scores too
            assert ev["log10_p"] == pytest.approx(plain["log10_p"], abs=1e-3)
            assert res["wic"] == pytest.approx(plain["wic"], abs=1e-4)
            assert ev["raw_p_value"] is not None and ev["raw_log10_p"] != pytest.approx(plain["log10_p"], abs=1e-3)
        else:  # a dummy channel can stand in for a real one it nearly copies: nearly the same response
            assert ev["raw_p_value"] is None and ev["alignment"]["suspect_dim"] == 2 * ev["alignment"]["reference_dim"]
            # (the secrets are drawn per test session: 0.38 of 3.7 off in one draw, so the bound is relative too)
            assert ev["log10_p"] == pytest.approx(plain["log10_p"], abs=0.3, rel=0.2)
            # the same through the audit server's four calls: the alignment is fitted on what `vision` answers
            from guardvla.audit.server import ServerConfig, build_server

            from test_audit import TOKEN

            srv = build_server(tmp_path / name / "final", {TOKEN: "verifier"}, ServerConfig(port=0),
                               log_event=lambda e: None).start()
            try:
                remote, _ = verify(srv.url, key, causal_smoke_cfg, token=TOKEN)
                remote = remote.to_dict()
            finally:
                srv.stop()
            assert remote["evidence"]["alignment"]["kind"] == "permutation"
            assert remote["log10_p"] == pytest.approx(res["log10_p"], abs=1e-3) and remote["decision"] == res["decision"]


@pytest.fixture(scope="module")
def vit_run(tmp_path_factory):
    """A causal smoke run of the pi-compact family on a SigLIP V (the fewest models a key needs)."""
    from guardvla.config import apply_overrides
    from guardvla.run.ownership import resolve_secrets
    from guardvla.run.presets import get_preset
    from guardvla.stages.demo import prepare_keys

    root = tmp_path_factory.mktemp("gv-vit")
    cfg = resolve_secrets(apply_overrides(get_preset("smoke"), [
        f"output_dir={root / 'runs'}", f"cache_dir={root / 'cache'}", "guard.imprint.method=keyed-head",
        "guard.imprint.key=draw", "guard.imprint.hidden=16", "guard.imprint.anchor=1", "model.family=pi-compact",
        "model.vision=siglip", "model.vision_width=64", "model.vision_layers=2", "guard.plan.decoy=0",
        "guard.plan.null_clean=0", "guard.plan.null_noise=0", "guard.plan.heldout_clean=0", "guard.plan.other_owner=",
        "guard.calibrate.rule=floor", "guard.calibrate.wic_floor=0.5"]))
    prepare_keys(cfg, progress=False, other_owner=False)
    return cfg


def test_a_rotated_permuted_or_widened_vit_copy_is_read_as_the_released_model(vit_run, tmp_path):
    from guardvla.audit.suspect import LocalSuspect
    from guardvla.guard.key import load_key
    from guardvla.guard.verify import observe, verify
    from guardvla.models import from_pretrained

    out = Path(vit_run.output_dir) / vit_run.name
    key = load_key(out / "key")
    src = out / "models" / "watermarked" / "final"
    plain, _ = verify(src, key, vit_run)
    plain = plain.to_dict()
    for name in ("permute", "rotate", "widen"):
        run_attack(create_attack(name), src, tmp_path / name)
        res, _ = verify(tmp_path / name / "final", key, vit_run)
        res = res.to_dict()
        ev = res["evidence"]
        kind = ev["alignment"]["kind"]
        assert kind in ("permutation", "orthogonal"), name
        # the map is fitted on plain frames: it undoes the symmetry, so the copy's aligned response is the released
        # model's read through the same kind of map (the selection may read the untouched model through another:
        # on this tiny ViT an orthogonal map fits it too; with dummy channels, nearly: a dummy can stand in)
        want = plain["log10_p"] if kind == plain["evidence"]["alignment"]["kind"] else key.evidence.measure(
            LocalSuspect(from_pretrained(src)), observe(src, vit_run).images, kinds=(kind,))["log10_p"]
        assert ev["log10_p"] == pytest.approx(want, abs=0.3 if name == "widen" else 0.05, rel=0.2 if name == "widen"
                                              else 0), (name, kind)
