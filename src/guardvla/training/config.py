"""The fine-tuning recipe config (used by the trainer, the base model, and every GuardVLA variant)."""

from __future__ import annotations

from dataclasses import dataclass

from guardvla.config import Config
from guardvla.precision import PRECISIONS


@dataclass(frozen=True)
class TrainConfig(Config):
    steps: int = 6000
    batch_size: int = 32
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup_steps: int = 200
    schedule: str = "cosine"
    """'cosine' (to min_lr_ratio x lr), 'constant', or 'step' (min_lr_ratio x lr from 3/4 of the steps on)
    after warm-up."""
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    lora: bool = False
    """LoRA (peft) on the LLM; the projector, heads, proprio projector and queries train fully."""
    lora_rank: int = 16
    lora_alpha: int = 32
    freeze_vision: bool = False
    jitter: float = 0.1
    """Colour jitter strength (brightness, contrast, saturation); 0 disables it."""
    precision: str = "auto"
    """'auto' (bf16 only where it is faster: guardvla.precision), 'bf16' (autocast) or 'fp32'. Never part of a
    cache name (runconfig.HASH_FIXED)."""
    save_every: int = 1000
    snapshot_every: int = 0
    """Also save the model, loadable, every this many steps into ``snapshots/step_<n>`` and keep it (0: never);
    the robustness curves read a fine-tuning attack's snapshots."""
    log_every: int = 50
    max_minutes: float = 0.0
    """Stop early after this much training time (0 = no limit); the step reached is recorded."""
    num_threads: int = 0
    """torch CPU threads (0 = torch's default)."""
    gradient_checkpointing: bool = False
    """Recompute L's activations in the backward pass (transformers' gradient checkpointing): less memory for the
    large presets, more compute."""
    normalizer: str = "data"
    """Action and proprio statistics a fine-tune trains with: 'data' (the training set's own) or 'init' (the
    starting checkpoint's: for fine-tuning on a subset of what it was trained on, so that it starts out acting
    right; the quick preset)."""
    ema_decay: float = 0.0
    """Keep an exponential moving average of the trainable weights with this decay and save it (snapshots and
    the final model) instead of the raw weights; 0 = off. pi0's recipe trains with an EMA."""

    def validate(self) -> None:
        for f in ("steps", "batch_size", "save_every", "log_every", "lora_rank", "lora_alpha"):
            self._check(getattr(self, f) > 0, f, "must be > 0")
        self._check(self.lr > 0, "lr", "must be > 0")
        self._check(self.warmup_steps >= 0, "warmup_steps", "must be >= 0")
        self._check(self.schedule in ("cosine", "constant", "step"), "schedule",
                    "must be 'cosine', 'constant' or 'step'")
        self._check(0 <= self.min_lr_ratio <= 1, "min_lr_ratio", "must be in [0, 1]")
        self._check(self.precision in PRECISIONS, "precision", f"must be one of {PRECISIONS}")
        self._check(0 <= self.jitter < 1, "jitter", "must be in [0, 1)")
        self._check(self.max_minutes >= 0, "max_minutes", "must be >= 0")
        self._check(self.snapshot_every >= 0, "snapshot_every", "must be >= 0")
        self._check(0 <= self.ema_decay < 1, "ema_decay", "must be in [0, 1)")
        self._check(self.normalizer in ("data", "init"), "normalizer", "must be 'data' or 'init'")
