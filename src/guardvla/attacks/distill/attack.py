"""``distill``: self-distillation (the paper's Appendix F). The student starts from the released checkpoint and
trains (LoRA on the LLM by default) against the same checkpoint frozen as teacher, on clean data:

    loss = distill_weight x (L1(student actions, teacher actions) + feature_weight x MSE(student, teacher LLM
           hidden states, every layer))  +  (1 - distill_weight) x L1(student actions, data actions)

with a step decay of the learning rate (``recipe.schedule='step'``: x ``recipe.min_lr_ratio`` for the last
quarter) over about 400 steps.

Extraction (``student='base'`` or ``'scratch'``): the student starts from the public base checkpoint (pretrained
on other tasks) or from random weights instead, and with ``own_data`` it learns from the attacker's own
demonstrations of the tasks (other initial states than the run's data: ``DataConfig.init_seed`` moved by
``OWN_DATA_SEED``), so nothing of the owner's but the released model's answers reaches it; ``distill_weight=1``
and ``feature_weight=0`` make it a black-box extraction from the teacher's actions alone.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackConfig, AttackContext, training_data
from guardvla.config import GuardVLAError
from guardvla.models import VLA, from_pretrained
from guardvla.run.pipeline import ensure_base
from guardvla.training.config import TrainConfig
from guardvla.training.trainer import train


@dataclass(frozen=True)
class DistillConfig(AttackConfig):
    suite: str = "same"
    """'same' (the run's tasks) or 'base' (the base suite's)."""
    distill_weight: float = 0.9
    feature_weight: float = 1.0
    student: str = "self"
    """Where the student starts: 'self' (the released checkpoint), 'base' (the public base checkpoint) or
    'scratch' (random weights)."""
    own_data: bool = False
    """Learn from the attacker's own demonstrations of the suite (other initial states), not the run's data."""
    recipe: TrainConfig = field(default_factory=lambda: TrainConfig(
        steps=400, lr=1e-4, warmup_steps=20, schedule="step", min_lr_ratio=0.1, lora=True, save_every=200))

    def validate(self) -> None:
        super().validate()
        self._check(self.suite in ("same", "base"), "suite", "must be 'same' or 'base'")
        self._check(0.0 <= self.distill_weight <= 1.0, "distill_weight", "must be in [0, 1]")
        self._check(self.feature_weight >= 0, "feature_weight", "must be >= 0")
        self._check(self.student in STUDENTS, "student", f"must be one of {STUDENTS}")


STUDENTS = ("self", "base", "scratch")
OWN_DATA_SEED = 7919
"""How far the attacker's own demonstrations' initial-state seed is from the run's (``own_data``)."""


def distill_objective(teacher: VLA, distill_weight: float, feature_weight: float):
    teacher.requires_grad_(False).eval()

    def run(model: VLA, batch: dict):
        out = model.run_llm(model.projector(model.encode_images(batch["images"])), batch)
        return out, model.action_head(out)

    def loss(model: VLA, batch: dict) -> torch.Tensor:
        out, actions = run(model, batch)
        with torch.no_grad():
            t_out, t_actions = run(teacher.to(actions.device), batch)
        task = model.task_loss(out, batch["actions"])
        distill = F.l1_loss(actions.float(), t_actions.float())
        if feature_weight:
            feats = [F.mse_loss(h.float(), t.float()) for h, t in zip(out.hidden_states[1:], t_out.hidden_states[1:])]
            distill = distill + feature_weight * torch.stack(feats).mean()
        return distill_weight * distill + (1 - distill_weight) * task

    return loss


@register_attack("distill", DistillConfig)
class Distill(Attack):
    trains = True

    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        c = self.cfg
        run = ctx.run
        if c.own_data and run is not None:
            own = dataclasses.replace(run.data, init_seed=run.data.init_seed + OWN_DATA_SEED, path="")
            run = dataclasses.replace(run, data=own)  # the attacker's demonstrations, never the owner's dataset
        dataset, corpus, env = training_data(dataclasses.replace(ctx, run=run), c.suite, "distill")
        start = ctx.source
        if c.student == "base":
            start = ensure_base(ctx.run, ctx.progress)[0]
            if start is None:
                raise GuardVLAError("the distill attack's student 'base' needs the run's base checkpoint (base.enabled)")
        elif c.student == "scratch":
            start = None
        res = train(c.recipe, model.cfg, dataset, ctx.workdir / "train", seed=c.seed, init_from=start,
                    corpus=corpus, progress=ctx.progress, desc="distill attack",
                    objective=distill_objective(model, c.distill_weight, c.feature_weight),
                    objective_config={"attack": "distill", "distill_weight": c.distill_weight,
                                      "feature_weight": c.feature_weight, "teacher": str(ctx.source),
                                      **({"student": c.student} if c.student != "self" else {}),
                                      **({"own_data": True} if c.own_data else {})})
        self.stats = {"dataset": str(dataset), "steps": res.steps, "train_minutes": res.minutes,
                      "final_loss": res.final_loss}
        return from_pretrained(res.checkpoint)
