"""Named, complete run configs with a did-you-mean lookup.

- ``smoke``: seconds-scale path checks and tests (two tasks, a handful of demos, a tiny model, a few steps; every
  model is CRASHED: it shows nothing).
- ``quick``: the main job in under 5 minutes: two tasks, 8 demos each, the shipped task model of the embedded
  default as the start (``guard.init='shipped'``, its action statistics kept: ``normalizer='init'``), 90-step
  fine-tunes of four models (the watermarked one with the causal imprint at weight 2 and anchor 1, a clean
  co-training negative, two held-out clean models; the untouched start is a negative too), decided by the exact
  p-value (docs/evidence.md), so no null model is trained (tau_wic is H_c's own boundary 0.5 for the paper's
  reading: ``calibrate.rule='floor'``), a 60-step co-training on 256 frames, 6 rollouts per task.
- ``default``: the embedded benchmark on this kind of laptop (four Meta-World tasks, 50 demos each, a base model
  pretrained on eight other tasks) with the causal watermark (docs/causal.md: the keyed-head imprint with the
  feature anchor and full-batch pairs, the carrier at amplitude 8, contrast co-training, tau_wic at least 0.5) and
  300-step safe fine-tunes of batch 16: the main job, within 30 minutes on 2 CPU cores.
- ``paper``: the embedded default with the paper's recipe (no imprint: the evidence is a fingerprint of the
  released checkpoint, docs/verification.md) and 500-step fine-tunes of batch 32, as the paper-recipe benchmarks
  measured it (they ran when it was called ``default``); the paper's public secret ``010101`` and carrier key 0,
  to reproduce the paper (every other preset draws both per run).
- ``causal``: the causal watermark with the 500 x 32 recipe, as the causal benchmarks measured it.
- ``adapter-compact``: ``paper`` with the VLA-Adapter-like family (Qwen2 decoder, bridge-attention head).
- ``pi-compact``: ``paper`` with the pi0.5-like family (SigLIP ViT, Gemma decoder, flow-matching action expert
  with horizon 10, EMA weights) and the warp carrier, as the paper protects pi0.5.
- ``oft-paper-size``, ``adapter-paper-size``, ``pi-paper-size``: the three families at the paper's sizes (7B, 0.5B
  and 2B+0.3B LLMs, 224-pixel ViT towers), LoRA rank 32 with gradient checkpointing (precision 'auto': bf16 on
  GPUs that support it); for GPUs (random initialisation: nothing is downloaded, so they are trained here from the
  base up).
- ``libero``: ``paper`` on LIBERO-Spatial (the libero extra, docs/libero.md): expert demonstrations from
  sampled placements, a base model pretrained on LIBERO-Object, 64-pixel views for the CPU, 10 trials per task.
- ``libero-default``: the default's causal watermark and exact p-value on a CPU cut of a LIBERO suite (three tasks,
  10 demonstrations each, no base: the task model trains from scratch for 2,500 steps; a clean, a noise model and
  the untouched task model as co-training negatives, a held-out clean model, no null models; 4 trials per task).
  ``benchmarks/libero_demo.py --suite object`` runs it on another suite.
"""

from __future__ import annotations

import dataclasses

from guardvla.runconfig import BaseConfig, DataConfig, EnvConfig, EvalConfig, RunConfig, TrainConfig
from guardvla.runconfig.guard import CalibrateConfig, CotrainConfig, GuardConfig, ImprintConfig, PlanConfig, VerifyConfig
from guardvla.envs.libero.tasks import suite_tasks
from guardvla.plugins import check_name
from guardvla.models.config import ModelConfig

_TINY_MODEL = ModelConfig(image_size=64, vision_width=32, vision_grid=2, hidden_size=64, num_layers=2, num_heads=2,
                          intermediate_size=128, projector_hidden=64, head_hidden=64, max_text_len=12)

_VIT_L = dict(image_size=224, patch_size=14, vision="fused-vit", vision_width=1024, vision_layers=24)
_PAPER_MODELS = {
    # Llama-2 7B sizes behind DINOv2-L + SigLIP-L-sized towers, OFT's 8 x 7 chunk
    "oft-paper-size": ModelConfig(family="oft-compact", **_VIT_L, hidden_size=4096, num_layers=32, num_heads=32,
                                  intermediate_size=11008, projector_hidden=8192, head_hidden=4096, max_text_len=32),
    # Qwen2.5-0.5B sizes (grouped-query attention, 2 KV heads), the bridge head on all 24 layers
    "adapter-paper-size": ModelConfig(family="adapter-compact", **_VIT_L, hidden_size=896, num_layers=24,
                                      num_heads=14, num_kv_heads=2, intermediate_size=4864, projector_hidden=3584,
                                      head_hidden=896, max_text_len=32),
    # PaliGemma's Gemma 2B (1 KV head) and SigLIP so400m-sized tower, a 1024-wide 18-block flow expert, horizon 10
    "pi-paper-size": ModelConfig(family="pi-compact", image_size=224, patch_size=14, vision="siglip",
                                 vision_width=1152, vision_layers=27, hidden_size=2048, num_layers=18, num_heads=8,
                                 num_kv_heads=1, intermediate_size=16384, projector_hidden=2048, head_hidden=4096,
                                 chunk_size=10, expert_layers=18, expert_width=1024, max_text_len=48),
}
"""The paper's sizes for the three compact families (random init: no weights are downloaded); GPU presets."""
_PAPER_RECIPE = TrainConfig(steps=20000, batch_size=8, lr=5e-4, warmup_steps=500, lora=True, lora_rank=32,
                            lora_alpha=16, gradient_checkpointing=True, save_every=2000)
"""OpenVLA-OFT's fine-tuning recipe (LoRA rank 32, batch 8, lr 5e-4) with gradient checkpointing; precision 'auto'
is bf16 on a GPU that supports it."""

_CAUSAL = dict(carrier_options=("amplitude=8",), imprint=ImprintConfig(method="keyed-head", anchor=10.0, pairs="full", key="draw"),
               cotrain=CotrainConfig(contrast=True), calibrate=CalibrateConfig(wic_floor=0.5))
_FAST_COTRAIN = CotrainConfig(contrast=True, steps=150, decay_after=100, frames=1024)
"""Co-training for the main job: 150 steps on 1,024 frames (its 200-step run on 2,048 had converged by step 100)."""
"""The causal watermark (docs/causal.md): the keyed-head imprint with the feature anchor and full-batch pairs, the
carrier at amplitude 8, contrast co-training, tau_wic at least 0.5."""
_DEMO_RECIPE = TrainConfig(steps=300, batch_size=16, lr=1e-4, warmup_steps=25, save_every=150)
"""The default's safe fine-tune: 300 steps of batch 16 (the causal step is the batch twice, with and without the
secret), a fifth of the samples of the 500 x 32 recipe, so that the main job fits 30 minutes on 2 CPU cores."""
_SHIPPED_TASK = "shipped"
PAPER_SECRET = "010101"
"""The paper's printed secret, with the carrier's key 0: public, so only ``--preset paper`` (kept to reproduce the
paper) uses it; every other preset draws its secret and carrier key per run (guardvla/run/ownership.py)."""

PRESETS: dict[str, RunConfig] = {
    "smoke": RunConfig(
        name="smoke",
        env=EnvConfig(tasks=("drawer-close", "button-press-topdown"), image_size=64),
        data=DataConfig(episodes_per_task=2),
        base=BaseConfig(tasks=("drawer-open",), episodes_per_task=1,
                        train=TrainConfig(steps=3, batch_size=4, warmup_steps=1, save_every=2, log_every=1)),
        model=_TINY_MODEL,
        train=TrainConfig(steps=4, batch_size=4, warmup_steps=1, save_every=2, log_every=1),
        eval=EvalConfig(episodes_per_task=2, batch_envs=2, num_workers=1, max_steps=24, execute_steps=8),
        guard=GuardConfig(recipe=TrainConfig(steps=4, batch_size=4, warmup_steps=1, save_every=2, log_every=1),
                          cotrain=CotrainConfig(steps=6, batch_size=4, frames=24, decay_after=3, head_hidden=32),
                          verify=VerifyConfig(episodes_per_task=2, steps_per_trial=2)),
    ),
    "quick": RunConfig(
        name="quick",
        env=EnvConfig(tasks=("drawer-close", "button-press-topdown")),
        data=DataConfig(episodes_per_task=8),
        train=TrainConfig(max_minutes=30.0),  # the shipped task model's recipe (its name), never trained here
        guard=GuardConfig(**{**_CAUSAL, "imprint": dataclasses.replace(_CAUSAL["imprint"], weight=2.0, anchor=1.0),
                             "cotrain": CotrainConfig(contrast=True, steps=60, decay_after=40, lr=1e-3, frames=256),
                             "calibrate": CalibrateConfig(rule="floor", wic_floor=0.5)},
                          init=_SHIPPED_TASK,
                          recipe=TrainConfig(steps=90, batch_size=16, lr=1e-4, warmup_steps=10, save_every=45,
                                             normalizer="init"),
                          plan=PlanConfig(noise=0, null_clean=0, null_noise=0, heldout_clean=2, decoy=0,
                                          other_owner="", base_negative=True),
                          verify=VerifyConfig(episodes_per_task=6)),
    ),
    "default": RunConfig(name="default", train=TrainConfig(max_minutes=30.0),
                         guard=GuardConfig(**{**_CAUSAL, "cotrain": _FAST_COTRAIN}, recipe=_DEMO_RECIPE,
                                           plan=PlanConfig(base_negative=True), verify=VerifyConfig(episodes_per_task=8))),
    "paper": RunConfig(name="paper", train=TrainConfig(max_minutes=30.0),
                       guard=GuardConfig(owner_secret=PAPER_SECRET, carrier_key="",
                                         verify=VerifyConfig(episodes_per_task=8))),
    "causal": RunConfig(name="causal", train=TrainConfig(max_minutes=30.0),
                        guard=GuardConfig(**_CAUSAL, verify=VerifyConfig(episodes_per_task=8))),
    "adapter-compact": RunConfig(name="adapter-compact", model=ModelConfig(family="adapter-compact"),
                                 train=TrainConfig(max_minutes=30.0),
                                 guard=GuardConfig(verify=VerifyConfig(episodes_per_task=8))),
    "pi-compact": RunConfig(
        name="pi-compact",
        model=ModelConfig(family="pi-compact", vision="siglip", chunk_size=10, flow_steps=10, expert_layers=2,
                          expert_width=128),
        base=BaseConfig(train=TrainConfig(steps=4000, ema_decay=0.999)),
        train=TrainConfig(max_minutes=30.0, ema_decay=0.999),
        guard=GuardConfig(carrier="warp", verify=VerifyConfig(episodes_per_task=8),
                          recipe=TrainConfig(steps=500, lr=1e-4, warmup_steps=25, save_every=250, ema_decay=0.99)),
    ),
    **{name: RunConfig(
        name=name, model=model, train=_PAPER_RECIPE,
        base=BaseConfig(train=dataclasses.replace(_PAPER_RECIPE, steps=4000, lora=False)),
        eval=EvalConfig(batch_envs=10, num_workers=4),
        guard=GuardConfig(carrier="warp" if model.family == "pi-compact" else "stego-residual",
                          recipe=dataclasses.replace(_PAPER_RECIPE, steps=2000),
                          cotrain=CotrainConfig(steps=2000, decay_after=1000, batch_size=8),
                          verify=VerifyConfig(episodes_per_task=50))) for name, model in _PAPER_MODELS.items()},
    "libero": RunConfig(
        name="libero",
        env=EnvConfig(backend="libero", tasks=suite_tasks("spatial"), image_size=64),
        data=DataConfig(episodes_per_task=20),
        base=BaseConfig(tasks=suite_tasks("object"), episodes_per_task=10),
        model=ModelConfig(image_size=64),
        train=TrainConfig(max_minutes=30.0),
        eval=EvalConfig(episodes_per_task=10, batch_envs=5, expert_reference=False),
        guard=GuardConfig(verify=VerifyConfig(episodes_per_task=10)),
    ),
    "libero-default": RunConfig(
        name="libero-default",
        env=EnvConfig(backend="libero", tasks=suite_tasks("spatial")[:3], image_size=64),
        data=DataConfig(episodes_per_task=10),
        base=BaseConfig(enabled=False),
        model=ModelConfig(image_size=64),
        train=TrainConfig(steps=2500, max_minutes=30.0),
        eval=EvalConfig(episodes_per_task=4, batch_envs=4, expert_reference=False),
        guard=GuardConfig(**{**_CAUSAL, "cotrain": _FAST_COTRAIN,
                             "calibrate": CalibrateConfig(rule="floor", wic_floor=0.5)},
                          recipe=_DEMO_RECIPE,
                          plan=PlanConfig(null_clean=0, null_noise=0, decoy=0, other_owner="", base_negative=True),
                          verify=VerifyConfig(episodes_per_task=4)),
    ),
}
ENV_PRESETS = {"metaworld": "default", "libero": "libero"}
"""The preset ``--env NAME`` stands for (``guardvla demo --env libero``)."""


def get_preset(name: str) -> RunConfig:
    check_name("preset", name, PRESETS)
    return PRESETS[name]
