"""Registry-driven: every family folder under guardvla/models is tested without being listed here."""

import pytest
import torch
import torch.nn as nn

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.models import LLMOutput, available_families, create_model, from_pretrained
from guardvla.models.config import VISION_BACKBONES
from guardvla.run.presets import get_preset

FAMILIES = available_families()
CORPUS = ["close the drawer", "open the door"]


def test_registry_has_the_compact_families():
    assert {"oft-compact", "adapter-compact", "pi-compact", "openvla-oft", "vla-adapter", "pi05"} <= set(FAMILIES)


def _model(family, vision="cnn"):
    """A tiny model of the family: random from the smoke preset's config, or, for a family read from a published
    layout (openvla-oft, vla-adapter, pi05), a tiny checkpoint written in that layout (tests/oft_layout.py)."""
    import dataclasses
    import tempfile
    from pathlib import Path

    if family in ("openvla-oft", "vla-adapter", "pi05"):
        from oft_layout import write_tiny_oft, write_tiny_pi05, write_tiny_vla_adapter

        if vision != "cnn":  # the default argument: run once
            pytest.skip(f"{family}'s vision is the checkpoint's own")
        write = {"openvla-oft": write_tiny_oft, "vla-adapter": write_tiny_vla_adapter, "pi05": write_tiny_pi05}[family]
        return from_pretrained(write(Path(tempfile.mkdtemp()) / family))
    cfg = dataclasses.replace(get_preset("smoke").model, family=family, vision=vision)
    torch.manual_seed(0)
    return create_model(cfg, CORPUS)


def _batch(model, b=3):
    s = model.cfg.image_size
    ids, mask = model.tokenizer(["close the drawer", "open the door", "x"][:b], model.cfg.max_text_len)
    g = torch.Generator().manual_seed(1)
    return {"images": torch.randint(0, 256, (b, 2, 3, s, s), dtype=torch.uint8, generator=g),
            K.PROPRIO: torch.randn(b, K.PROPRIO_DIM, generator=g), "text_ids": ids, "text_mask": mask,
            "actions": torch.rand(b, model.cfg.chunk_size, K.ACTION_DIM, generator=g) * 2 - 1}


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("vision", VISION_BACKBONES)
def test_shapes_and_backward(family, vision):
    m = _model(family, vision)
    for name in ("vision", "projector", "llm", "action_head"):
        assert isinstance(getattr(m, name), nn.Module)
    batch = _batch(m)
    out = m(batch)
    assert out.shape == (3, m.cfg.chunk_size, K.ACTION_DIM)
    loss = m.loss(batch)
    loss.backward()
    assert torch.isfinite(loss)
    no_grad = [n for n, p in m.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.abs().sum())]
    assert no_grad == []  # every trainable parameter is used and learns


@pytest.mark.parametrize("family", FAMILIES)
def test_save_load_identity(family, tmp_path):
    m = _model(family).eval()
    batch = _batch(m)
    m.save_pretrained(tmp_path / "ckpt")
    m2 = from_pretrained(tmp_path / "ckpt").eval()
    with torch.no_grad():
        assert torch.equal(m(batch), m2(batch))
    assert type(m2) is type(m) and m2.cfg == m.cfg


@pytest.mark.parametrize("family", FAMILIES)
def test_checkpoint_of_another_family_is_refused(family, tmp_path):
    _model(family).save_pretrained(tmp_path / "ckpt")
    other = next(f for f in FAMILIES if f != family)
    with pytest.raises(GuardVLAError, match=f"is a '{family}' model, expected '{other}'"):
        from_pretrained(tmp_path / "ckpt", family=other)


class _Classifier(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.lin = nn.Linear(d, 1)

    def forward(self, out: LLMOutput):
        return torch.sigmoid(self.lin(out.last.mean(1))).squeeze(-1)


@pytest.mark.parametrize("family", FAMILIES)
def test_swap_api(family):
    m = _model(family).eval()
    batch = _batch(m)
    benign_p, benign_h = m.projector, m.action_head
    with torch.no_grad():
        before = m(batch)
        p_t = nn.Sequential(nn.Linear(m.vision.out_dim, m.cfg.hidden_size))
        h_c = _Classifier(m.cfg.hidden_size)
        with m.swapped(projector=p_t, head=h_c):
            assert m.projector is p_t and m.action_head is h_c
            prob = m(batch)
        assert prob.shape == (3,) and ((prob > 0) & (prob < 1)).all()
        assert m.projector is benign_p and m.action_head is benign_h
        assert torch.equal(m(batch), before)
        # the trigger projector changes what the LLM sees
        with m.swapped(projector=p_t):
            assert not torch.allclose(m(batch), before)
    with pytest.raises(RuntimeError):
        with m.swapped(head=h_c):
            raise RuntimeError("boom")
    assert m.action_head is benign_h


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(GuardVLAError, match="no GuardVLA checkpoint"):
        from_pretrained(tmp_path / "nothing")


@pytest.mark.parametrize("family", FAMILIES)
def test_overfits_one_batch(family):
    """The family's own loss falls (measured on the same noise draws: a flow-matching loss is stochastic) and so
    does the L1 error of the actions its forward pass returns."""
    m = _model(family)
    batch = _batch(m)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)

    def fixed_loss():
        torch.manual_seed(0)
        with torch.no_grad():
            return float(m.loss(batch))

    def action_l1():
        with torch.no_grad():
            return float(nn.functional.l1_loss(m(batch), batch["actions"]))

    first, first_l1 = fixed_loss(), action_l1()
    # (steps, action-L1 ratio): VLA-Adapter's head starts every row of the chunk from the same zero latents (only
    # RoPE tells them apart); pi0.5's velocity loss spreads over 32 padded action dimensions, 7 of them real; OFT reads
    # 56 action slots whose input embeddings are all zero
    steps, ratio = {"vla-adapter": (150, 0.7), "pi05": (150, 0.9), "openvla-oft": (100, 0.7)}.get(family, (60, 0.7))
    for _ in range(steps):
        loss = m.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert fixed_loss() < 0.5 * first and action_l1() < ratio * first_l1


@pytest.mark.parametrize("preset,low,high", [("oft-paper-size", 6.5e9, 8e9), ("adapter-paper-size", 0.8e9, 1.5e9),
                                             ("pi-paper-size", 2.2e9, 3.5e9)])
def test_paper_size_presets_build_at_their_scale(preset, low, high):
    """Built on the meta device (no memory): the paper's sizes, grouped-query attention where the LLM has it."""
    cfg = get_preset(preset)
    with torch.device("meta"):
        m = create_model(cfg.model, CORPUS)
    assert low < sum(p.numel() for p in m.parameters()) < high
    assert cfg.guard.recipe.gradient_checkpointing and cfg.guard.recipe.precision == "auto"  # bf16 on GPUs
    if cfg.model.num_kv_heads:
        assert m.llm.config.num_key_value_heads == cfg.model.num_kv_heads


def test_gradient_checkpointing_gives_the_same_gradients():
    m = _model("oft-compact")
    batch = _batch(m)
    m.train()
    m.loss(batch).backward()
    ref = {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}
    m.zero_grad()
    m.llm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    assert m.llm.is_gradient_checkpointing
    m.loss(batch).backward()
    for n, p in m.named_parameters():
        if n in ref:
            torch.testing.assert_close(p.grad, ref[n], msg=n)
