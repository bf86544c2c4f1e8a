"""``surrogate``: removal without the owner's key. The attacker guesses how the detector works (the paper is
public) but has neither P_t, H_c nor the secret, so they build a surrogate detector of their own and suppress it:

1. ``negatives`` clean models of their own: the public starting checkpoint (``guard.init``) fine-tuned on clean
   data with the attacker's seeds (``negative_recipe``);
2. a surrogate (P_t', H_c') co-trained to tell the released model from those, on ordinary frames (the attacker
   does not know the secret; ``cotrain``);
3. the adaptive attack's loss with the surrogate frozen in place of the owner's modules.

attack.json records the surrogate's final co-training probabilities (how well it separated the released model).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from guardvla.attacks import register_attack
from guardvla.attacks.adaptive.attack import TriggerHalf, adaptive_objective
from guardvla.attacks.base import Attack, AttackConfig, AttackContext, training_data
from guardvla.config import GuardVLAError
from guardvla.runconfig.guard import CotrainConfig
from guardvla.guard.trigger import cotrain, dataset_frames
from guardvla.models import VLA, from_pretrained
from guardvla.run.pipeline import resolve_init
from guardvla.training.config import TrainConfig
from guardvla.training.trainer import train


@dataclass(frozen=True)
class SurrogateConfig(AttackConfig):
    negatives: int = 2
    negative_recipe: TrainConfig = field(default_factory=lambda: TrainConfig(steps=500, lr=1e-4, warmup_steps=25,
                                                                             save_every=250))
    cotrain: CotrainConfig = field(default_factory=lambda: CotrainConfig(trigger_input="ordinary"))
    lambda_remove: float = 0.01
    recipe: TrainConfig = field(default_factory=lambda: TrainConfig(steps=1500, lr=1e-4, warmup_steps=50,
                                                                    lora=True, save_every=500))

    @property
    def frames_seed(self) -> int:
        """Seed of the frames the surrogate is co-trained on (``dataset_frames``)."""
        return self.cotrain.seed + self.seed

    def validate(self) -> None:
        super().validate()
        self._check(self.negatives >= 1, "negatives", "must be >= 1 (the surrogate's clean anchor)")
        self._check(self.lambda_remove >= 0, "lambda_remove", "must be >= 0")
        self._check(self.cotrain.trigger_input == "ordinary", "cotrain",
                    "must query with ordinary frames (trigger_input='ordinary': the attacker has no secret)")


def surrogate_detector(c: SurrogateConfig, released: VLA, negatives: list[VLA], dataset, progress: bool = False):
    """Step 2: the attacker's (P_t', H_c', co-training record), telling ``released`` from their ``negatives`` on
    ordinary frames of ``dataset``."""

    frames = dataset_frames(dataset, c.cotrain.frames, c.frames_seed, released.cfg.chunk_size)
    return cotrain(released, [(m, "clean") for m in negatives], frames, c.cotrain, progress=progress)


@register_attack("surrogate", SurrogateConfig)
class Surrogate(Attack):
    trains = True

    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        dataset, corpus, _ = training_data(ctx, "same", "surrogate")
        run, c = ctx.run, self.cfg
        start, _ = resolve_init(run, ctx.progress)
        if start is None:
            raise GuardVLAError("the surrogate attack needs a public starting checkpoint (guard.init is 'scratch')")
        negs = []
        for i in range(c.negatives):
            res = train(c.negative_recipe, model.cfg, dataset, ctx.workdir / f"negative-{i + 1}",
                        seed=10_000 + 97 * c.seed + i, init_from=start, corpus=corpus, progress=ctx.progress,
                        desc=f"surrogate negative {i + 1}")
            negs.append(from_pretrained(res.checkpoint))
        p_t, h_c, record = surrogate_detector(c, from_pretrained(ctx.source), negs, dataset, progress=ctx.progress)
        res = train(c.recipe, model.cfg, dataset, ctx.workdir / "train", seed=c.seed, init_from=ctx.source,
                    corpus=corpus, progress=ctx.progress, desc="surrogate attack", batch_transform=TriggerHalf(),
                    objective=adaptive_objective(p_t, h_c, c.lambda_remove),
                    objective_config={"attack": "surrogate", "lambda_remove": c.lambda_remove,
                                      "negatives": c.negatives})
        last = record["history"][-1]
        self.stats = {"dataset": str(dataset), "steps": res.steps, "train_minutes": res.minutes,
                      "final_loss": res.final_loss, "surrogate_p_released": last["p_pos"],
                      "surrogate_p_negative_max": last["p_neg_max"], "surrogate_seconds": record["train_seconds"]}
        return from_pretrained(res.checkpoint)
