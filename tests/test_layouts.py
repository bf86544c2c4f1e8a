"""Published checkpoint layouts (guardvla/models/<family>/layout.py), on tiny folders the tests write key by key:
every tensor is read into the right module, nothing is left over, broken folders get one-line errors, export
writes the same layout back, and GuardVLA's steps (fine-tuning, co-training, trigger mode) run on the result."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from oft_layout import write_tiny_oft

from guardvla.config import GuardVLAError
from guardvla.models import external_layout, from_pretrained
from guardvla.models.openvla_oft import layout as oft


@pytest.fixture(scope="module")
def tiny_oft(tmp_path_factory):
    return write_tiny_oft(tmp_path_factory.mktemp("oft") / "ckpt")


def _file_tensors(folder: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    out = {}
    for f in sorted(folder.glob("*.safetensors")):
        out.update(load_file(str(f)))
    for f in folder.glob("*--*checkpoint.pt"):
        comp = f.name.split("--")[0]
        out.update({f"{comp}/{k}": v for k, v in torch.load(f, weights_only=True).items()})
    return out


def test_every_tensor_lands_in_its_module(tiny_oft):
    assert external_layout(tiny_oft) is oft
    m = from_pretrained(tiny_oft)
    assert m.family == "openvla-oft" and m.cfg.views == 2 and m.cfg.chunk_size == 8
    files = _file_tensors(tiny_oft)
    state = m.state_dict()
    assert len(state) == len(files)  # one module tensor per file tensor
    torch.testing.assert_close(state["projector.fc3.weight"], files["projector.fc3.weight"])
    torch.testing.assert_close(state["vision.featurizer.blocks.1.ls2.scale_factor"],
                               files["vision_backbone.featurizer.blocks.1.ls2.scale_factor"])
    torch.testing.assert_close(state["llm.model.layers.1.mlp.down_proj.weight"],
                               files["language_model.model.layers.1.mlp.down_proj.weight"])
    torch.testing.assert_close(state["action_head.model.fc2.weight"], files["action_head/module.model.fc2.weight"])
    torch.testing.assert_close(state["proprio_projector.fc1.weight"], files["proprio_projector/module.fc1.weight"])
    assert m.vision.out_dim == 32 + 48 and m.arch["featurizer"]["reg_tokens"] == 4


def test_forward_reads_the_action_slots_and_the_statistics(tiny_oft):
    m = from_pretrained(tiny_oft).eval()
    n = m.normalizer  # OFT's q01/q99 bounds; the gripper (mask false) passes through unchanged
    assert float(n.unnormalize_action(torch.tensor([0.0] * 6 + [0.5]))[6]) == pytest.approx(0.5)
    assert float(n.unnormalize_action(torch.tensor([1.0] * 7))[0]) == pytest.approx(0.9)
    p = torch.tensor([[0.2, 0.4, 1.2, 1.0]])
    assert torch.allclose(n.normalize_proprio(p), torch.ones(1, 4), atol=1e-5)
    from guardvla.audit.suspect import LocalSuspect

    s = LocalSuspect(m)
    img = np.random.default_rng(0).integers(0, 255, (2, 2, 64, 64, 3), dtype=np.uint8)
    a = s.act(img, np.zeros((2, 4), np.float32), ["close the drawer", "open the door"])
    assert a.shape == (2, 8, 7) and np.isfinite(a).all()
    out = s.llm(m.projector(s.vision(img)), np.zeros((2, 4), np.float32), ["close the drawer"] * 2)
    seg = out.segments
    assert seg["bos"].start == 0 and seg["visual"].start == 1 and seg["query"].stop == out.last.shape[1]
    assert seg["query"].stop - seg["query"].start == 56  # chunk 8 x 7 action slots, OFT's parallel decoding


def test_broken_folders_are_one_line_errors(tiny_oft, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(tiny_oft, bad)
    (bad / "proprio_projector--5000_checkpoint.pt").unlink()
    with pytest.raises(GuardVLAError, match="expected one proprio_projector--"):
        from_pretrained(bad)
    shutil.copy(tiny_oft / "proprio_projector--5000_checkpoint.pt", bad / "proprio_projector--1_checkpoint.pt")
    shutil.copy(tiny_oft / "proprio_projector--5000_checkpoint.pt", bad / "proprio_projector--2_checkpoint.pt")
    with pytest.raises(GuardVLAError, match="found 2"):
        from_pretrained(bad)
    (bad / "proprio_projector--2_checkpoint.pt").unlink()
    sd = torch.load(bad / "action_head--5000_checkpoint.pt", weights_only=True)
    sd["module.model.extra.weight"] = torch.zeros(2)
    torch.save(sd, bad / "action_head--5000_checkpoint.pt")
    with pytest.raises(GuardVLAError, match="do not fit"):
        from_pretrained(bad)
    for f in bad.glob("model*"):
        f.unlink()
    (bad / "lora_adapter").mkdir()
    with pytest.raises(GuardVLAError, match="merge the adapter"):
        from_pretrained(bad)


def test_export_writes_the_same_layout_and_the_same_model(tiny_oft, tmp_path):
    m = from_pretrained(tiny_oft).eval()
    m.save_pretrained(tmp_path / "guardvla")  # GuardVLA's own format keeps the inferred arch
    g = from_pretrained(tmp_path / "guardvla").eval()
    assert json.loads((tmp_path / "guardvla" / "config.json").read_text())["family"] == "openvla-oft"
    x = oft.export(g, tmp_path / "released")
    names = lambda f: {k.split("/", 1)[-1] if "/" in k else k for k in _file_tensors(f)}  # noqa: E731
    assert names(x) == names(tiny_oft)
    assert sorted(p.name.split("--")[0] for p in x.glob("*--*checkpoint.pt")) == ["action_head", "proprio_projector"]
    back = from_pretrained(x).eval()
    from guardvla.audit.suspect import LocalSuspect

    img = np.random.default_rng(1).integers(0, 255, (2, 2, 64, 64, 3), dtype=np.uint8)
    prop, ins = np.zeros((2, 4), np.float32), ["press the button"] * 2
    np.testing.assert_allclose(LocalSuspect(back).act(img, prop, ins), LocalSuspect(m).act(img, prop, ins), atol=1e-6)


def test_guardvla_steps_run_on_a_published_checkpoint(tiny_oft, tiny_dataset, tmp_path):
    """Safe fine-tuning from the folder (the trainer takes it as init), then co-training and trigger mode."""
    from guardvla.runconfig import TrainConfig
    from guardvla.runconfig.guard import CotrainConfig
    from guardvla.guard.trigger import cotrain, dataset_frames, trigger_scores
    from guardvla.run.pipeline import backend_corpus
    from guardvla.training.trainer import train

    start = from_pretrained(tiny_oft)
    recipe = TrainConfig(steps=2, batch_size=2, warmup_steps=1, save_every=1, log_every=1, lora=True)
    res = train(recipe, start.cfg, tiny_dataset, tmp_path / "wm", seed=0, init_from=tiny_oft,
                corpus=backend_corpus("metaworld"), progress=False)
    tuned = from_pretrained(res.checkpoint)
    assert tuned.family == "openvla-oft"
    changed = [k for k, v in tuned.state_dict().items() if not torch.equal(v, start.state_dict()[k])]
    assert any(k.startswith("llm.model.layers") for k in changed)  # LoRA merged into the Llama weights
    frames = dataset_frames(tiny_dataset, 8, 0)
    p_t, h_c, _ = cotrain(tuned, [(start, "clean")], frames,
                          CotrainConfig(steps=3, batch_size=4, frames=8, head_hidden=16, precision="fp32"),
                          progress=False)
    s = trigger_scores(tuned, p_t, h_c, frames)
    assert s.shape == (8,) and ((s > 0) & (s < 1)).all()


@pytest.mark.parametrize("layout", ["openvla-oft", "pi05"])
def test_protect_takes_a_published_checkpoint_as_guard_init(layout, tiny_oft, smoke_cfg, tmp_path):
    from oft_layout import write_tiny_pi05

    from guardvla.config import apply_overrides
    from guardvla.stages.protect import protect

    init = tiny_oft if layout == "openvla-oft" else write_tiny_pi05(tmp_path / "pi05")
    cfg = apply_overrides(smoke_cfg, [f"guard.init={init}", f"output_dir={tmp_path}", "name=run"])
    rec = protect(cfg, only=["watermarked", "clean-1"], progress=False)
    models = [from_pretrained(r["checkpoint"]) for r in rec["models"]]
    assert [m.family for m in models] == [layout] * 2 and models[0].cfg == from_pretrained(init).cfg


@pytest.fixture(scope="module")
def tiny_va(tmp_path_factory):
    from oft_layout import write_tiny_vla_adapter

    return write_tiny_vla_adapter(tmp_path_factory.mktemp("va") / "ckpt")


def test_vla_adapter_folder_is_read_whole_and_exported_back(tiny_va, tmp_path):
    from guardvla.models.vla_adapter import layout as va

    assert external_layout(tiny_va) is va and not oft.is_layout(tiny_va)
    m = from_pretrained(tiny_va).eval()
    assert m.family == "vla-adapter" and m.cfg.num_kv_heads == 2 and m.arch["num_queries"] == 64
    files = _file_tensors(tiny_va)
    state = m.state_dict()
    assert len(state) == len(files)
    torch.testing.assert_close(state["action_queries.weight"], files["action_queries.weight"])
    torch.testing.assert_close(state["llm.layers.1.self_attn.k_proj.bias"],
                               files["language_model.model.layers.1.self_attn.k_proj.bias"])
    torch.testing.assert_close(state["action_head.model.mlp_resnet_blocks.1.gating_factor"],
                               files["action_head/module.model.mlp_resnet_blocks.1.gating_factor"])
    from guardvla.audit.suspect import LocalSuspect

    img = np.random.default_rng(2).integers(0, 255, (2, 2, 64, 64, 3), dtype=np.uint8)
    prop, ins = np.random.default_rng(3).normal(size=(2, 4)).astype(np.float32), ["open the door", "close the drawer"]
    a = LocalSuspect(m).act(img, prop, ins)
    assert a.shape == (2, 8, 7) and np.isfinite(a).all()
    b = LocalSuspect(m).act(img, prop * 0, ins)
    assert not np.allclose(a, b)  # proprio reaches the head (it never enters the LLM)
    one = LocalSuspect(m).act(img[:1], prop[:1], ins[:1])  # left padding + position ids: batch-independent
    np.testing.assert_allclose(one[0], a[0], atol=1e-5)
    x = va.export(m, tmp_path / "released")
    names = lambda f: {k.split("/", 1)[-1] if "/" in k else k for k in _file_tensors(f)}  # noqa: E731
    assert names(x) == names(tiny_va)
    np.testing.assert_allclose(LocalSuspect(from_pretrained(x)).act(img, prop, ins), a, atol=1e-6)


def test_vla_adapter_head_reads_layer_i_plus_1_at_the_shifted_slices(tiny_va):
    """Block i reads hidden layer i + 1: the first V positions and the 64 ending one before the last query."""
    m = from_pretrained(tiny_va).eval()
    from guardvla.audit.suspect import LocalSuspect

    s = LocalSuspect(m)
    img = np.zeros((1, 2, 64, 64, 3), np.uint8)
    with torch.no_grad():
        feats = m.projector(s.vision(img))
        out = m.run_llm(feats, s._text(np.zeros((1, 4), np.float32), ["open the door"]))
        base = m.action_head(out)
        last_q = out.segments["query"].stop - 1
        hs = [h.clone() for h in out.hidden_states]
        hs[-1][:, last_q] += 100.0  # the last query's state is not read
        hs[0][:, :] += 100.0  # nor is layer 0
        same = m.action_head(type(out)(tuple(hs), out.segments, out.attention_mask, out.extras))
        hs[1][:, out.segments["query"].start - 1] += 1.0  # the last prompt token of layer 1 is
        moved = m.action_head(type(out)(tuple(hs), out.segments, out.attention_mask, out.extras))
    torch.testing.assert_close(same, base)
    assert not torch.allclose(moved, base)


@pytest.mark.parametrize("variant", ["openpi", "openpi-embed-tokens", "lerobot"])
def test_pi05_folder_is_read_whole_and_exported_back(variant, tmp_path):
    from oft_layout import write_tiny_pi05

    from guardvla.audit.suspect import LocalSuspect
    from guardvla.models.pi05 import layout as pi

    src = write_tiny_pi05(tmp_path / "ckpt", lm_head_name=variant != "openpi-embed-tokens", lerobot=variant == "lerobot")
    assert external_layout(src) is pi
    m = from_pretrained(src).eval()
    assert m.family == "pi05" and m.cfg.chunk_size == 10 and m.arch["action_dim"] == 32
    from safetensors.torch import load_file

    files = load_file(str(src / "model.safetensors"))
    assert len(m.state_dict()) == len(files)
    img = np.random.default_rng(4).integers(0, 255, (2, 2, 64, 64, 3), dtype=np.uint8)
    prop = np.array([[0.1, 0.2, 0.5, 0.0], [-0.1, 0.1, 0.9, 1.0]], np.float32)
    ins = ["close the drawer", "press the button"]
    a = LocalSuspect(m).act(img, prop, ins)
    assert a.shape == (2, 10, 7) and np.isfinite(a).all()
    assert not np.allclose(a, LocalSuspect(m).act(img, prop[::-1].copy(), ins))  # the state enters as prompt bins
    one = LocalSuspect(m).act(img[:1], prop[:1], ins[:1])
    np.testing.assert_allclose(one[0], a[0], atol=1e-4)  # padding changes neither positions nor attention
    x = pi.export(m, tmp_path / "released")
    back = load_file(str(x / "model.safetensors"))
    strip = (lambda k: k[len("model."):]) if variant == "lerobot" else (lambda k: k)  # noqa: E731
    assert set(back) == {strip(k) for k in files}  # openpi's names (LeRobot's prefix dropped)
    np.testing.assert_allclose(LocalSuspect(from_pretrained(x)).act(img, prop, ins), a, atol=1e-5)


def test_pi05_prefix_never_sees_the_actions(tmp_path):
    """The VLM's keys and values do not depend on the noisy chunk; the expert's velocity depends on both."""
    from oft_layout import write_tiny_pi05

    m = from_pretrained(write_tiny_pi05(tmp_path / "ckpt")).eval()
    from guardvla.audit.suspect import LocalSuspect

    s = LocalSuspect(m)
    img = np.zeros((1, 2, 64, 64, 3), np.uint8)
    with torch.no_grad():
        out = m.run_llm(m.projector(s.vision(img)), s._text(np.zeros((1, 4), np.float32), ["open the door"]))
        x1, x2 = torch.zeros(1, 10, 32), torch.ones(1, 10, 32)
        t = torch.full((1,), 0.5)
        v1, v2 = m.action_head.velocity(out, x1, t), m.action_head.velocity(out, x2, t)
        k_before = [k.clone() for k, _ in out.extras["kv"]]
        m.action_head.velocity(out, x2, torch.full((1,), 0.9))
    assert not torch.allclose(v1, v2)
    assert all(torch.equal(a, b) for a, b in zip(k_before, [k for k, _ in out.extras["kv"]]))


def test_a_pi0_checkpoint_is_refused(tmp_path):
    from oft_layout import write_tiny_pi05
    from safetensors.torch import load_file, save_file

    src = write_tiny_pi05(tmp_path / "ckpt")
    t = load_file(str(src / "model.safetensors"))
    t["state_proj.weight"] = torch.zeros(32, 32)
    save_file(t, str(src / "model.safetensors"))
    with pytest.raises(GuardVLAError, match="pi0 checkpoint"):
        from_pretrained(src)


@pytest.mark.parametrize("layout", ["openvla-oft", "vla-adapter", "pi05"])
def test_model_config_comes_from_the_headers_without_the_weights(layout, tiny_oft, tiny_va, tmp_path, monkeypatch):
    """The model config a published folder implies, read without loading a tensor (what protect needs at 7B)."""
    import safetensors.torch
    from oft_layout import write_tiny_pi05

    from guardvla.models import checkpoint_model_config

    folder = {"openvla-oft": tiny_oft, "vla-adapter": tiny_va}.get(layout) or write_tiny_pi05(tmp_path / "pi05")
    want = from_pretrained(folder).cfg

    def no_weights(*a, **k):
        raise AssertionError("weights were loaded")

    monkeypatch.setattr(safetensors.torch, "load_file", no_weights)
    assert checkpoint_model_config(folder) == want
