"""``finetune``: the infringer fine-tunes the released model on clean data with a recipe of their own.

``suite='same'``: the run's own tasks (clean demonstrations, no secret); ``suite='base'``: another suite, the
base model's pretraining tasks (cross-dataset). ``recipe`` is the whole fine-tuning recipe (steps, learning rate,
schedule, LoRA or full; cross-method), e.g. ``--option recipe.lora=true --option recipe.lr=3e-4``; ``views=1``
reduces the model to one view while fine-tuning (cross-method).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackConfig, AttackContext, training_data
from guardvla.models import VLA, from_pretrained
from guardvla.training.config import TrainConfig
from guardvla.training.trainer import train


@dataclass(frozen=True)
class FinetuneConfig(AttackConfig):
    suite: str = "same"
    """'same' (the run's tasks) or 'base' (the base suite's tasks: cross-dataset)."""
    views: int = 0
    """0: the model's own views; 1: the fine-tune reduces the model to the third-person view (cross-method, as
    the paper's two views reduced to one): the attacked model reads that view alone from then on."""
    recipe: TrainConfig = field(default_factory=lambda: TrainConfig(steps=500, lr=1e-4, warmup_steps=25,
                                                                    save_every=250))

    def validate(self) -> None:
        super().validate()
        self._check(self.suite in ("same", "base"), "suite", "must be 'same' or 'base'")
        self._check(self.views in (0, 1, 2), "views", "must be 0 (the model's own), 1 or 2")


@register_attack("finetune", FinetuneConfig)
class Finetune(Attack):
    trains = True

    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        dataset, corpus, env = training_data(ctx, self.cfg.suite, "finetune")
        model_cfg = dataclasses.replace(model.cfg, views=self.cfg.views) if self.cfg.views else model.cfg
        res = train(self.cfg.recipe, model_cfg, dataset, ctx.workdir / "train", seed=self.cfg.seed,
                    init_from=ctx.source, corpus=corpus, progress=ctx.progress,
                    desc="finetune attack")
        self.stats = {"dataset": str(dataset), "tasks": list(env.tasks), "views": model_cfg.views, "steps": res.steps,
                      "train_minutes": res.minutes, "final_loss": res.final_loss}
        return from_pretrained(res.checkpoint)
