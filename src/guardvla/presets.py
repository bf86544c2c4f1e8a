"""Named, complete run configs with a did-you-mean lookup.

- ``quick``: seconds-scale smoke runs and tests (two tasks, a handful of demos, a tiny model, a few steps).
- ``default``: the embedded benchmark on this kind of laptop (four Meta-World tasks, 50 demos each, a base model
  pretrained on eight other tasks, about 30 minutes of fine-tuning on 2 CPU cores).
- ``causal``: ``default`` with the causal watermark (docs/causal.md): the keyed-head imprint with the feature
  anchor and full-batch pairs, the carrier at amplitude 8, contrast co-training, and tau_wic at least 0.5.
- ``adapter-compact``: ``default`` with the VLA-Adapter-like family (Qwen2 decoder, bridge-attention head).
- ``pi-compact``: ``default`` with the pi0.5-like family (SigLIP ViT, Gemma decoder, flow-matching action expert
  with horizon 10, EMA weights) and the warp carrier, as the paper protects pi0.5.
- ``libero``: ``default`` on LIBERO-Spatial (the libero extra, docs/libero.md): expert demonstrations from
  sampled placements, a base model pretrained on LIBERO-Object, 64-pixel views for the CPU, 10 trials per task.
"""

from __future__ import annotations

from guardvla.lookup import check_name
from guardvla.configs import BaseConfig, DataConfig, EnvConfig, EvalConfig, RunConfig, TrainConfig
from guardvla.envs.libero.tasks import suite_tasks
from guardvla.guard.config import CalibrateConfig, CotrainConfig, GuardConfig, ImprintConfig, VerifyConfig
from guardvla.models.config import ModelConfig

_TINY_MODEL = ModelConfig(image_size=64, vision_width=32, vision_grid=2, hidden_size=64, num_layers=2, num_heads=2,
                          intermediate_size=128, projector_hidden=64, head_hidden=64, max_text_len=12)

PRESETS: dict[str, RunConfig] = {
    "quick": RunConfig(
        name="quick",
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
    "default": RunConfig(name="default", train=TrainConfig(max_minutes=30.0),
                         guard=GuardConfig(verify=VerifyConfig(episodes_per_task=8))),
    "causal": RunConfig(name="causal", train=TrainConfig(max_minutes=30.0),
                        guard=GuardConfig(carrier_options=("amplitude=8",), verify=VerifyConfig(episodes_per_task=8),
                                          imprint=ImprintConfig(method="keyed-head", anchor=10.0, pairs="full"),
                                          cotrain=CotrainConfig(contrast=True),
                                          calibrate=CalibrateConfig(wic_floor=0.5))),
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
}
ENV_PRESETS = {"metaworld": "default", "libero": "libero"}
"""The preset ``--env NAME`` stands for (``guardvla demo --env libero``)."""


def get_preset(name: str) -> RunConfig:
    check_name("preset", name, PRESETS)
    return PRESETS[name]
