"""``adaptive``: the projector-invariant removal attack (the paper's Appendix F), by an attacker who holds the
owner's trigger modules. LoRA fine-tuning of the policy on clean data with P_t and H_c frozen:

    loss = L1(actions on ordinary frames, data)  +  lambda_remove x BCE(H_c(L(P_t(V(x_t)))), 0)

where x_t are the trigger-path inputs: the same frames with the owner's secret embedded when the key queries
with the secret and the attacker knows it (``knows_secret``), else the frames as they are. Half of each batch
serves the task, the other half the removal term. The benchmark sweeps ``lambda_remove`` upward until the
attacked model's SR falls below tau_sr.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackContext, RemovalConfig
from guardvla.guard.imprint import view_indices
from guardvla.models import VLA, from_pretrained
from guardvla.run.pipeline import backend_corpus, base_env_data, ensure_dataset
from guardvla.training.config import TrainConfig
from guardvla.training.trainer import train

TRIGGER_ROW = "adaptive_trigger_row"


@dataclass(frozen=True)
class AdaptiveConfig(RemovalConfig):
    lambda_remove: float = 0.01
    knows_secret: bool = True
    recipe: TrainConfig = field(default_factory=lambda: TrainConfig(steps=1500, lr=1e-4, warmup_steps=50,
                                                                    lora=True, save_every=500))


class TriggerHalf:
    """Batch transform: the second half of each raw batch becomes trigger-path input (the secret embedded in the
    key's views when ``embed`` is given), marked in ``TRIGGER_ROW``."""

    def __init__(self, embed=None, view_index=()):
        self.embed, self.view_index = embed, list(view_index)

    def __call__(self, batch: dict, gen: torch.Generator | None = None) -> dict:
        b = batch["images"].shape[0]
        half = b // 2
        out = dict(batch)
        images = batch["images"].clone()
        if self.embed is not None and b - half > 0:
            for v in self.view_index:
                images[half:, v] = self.embed(images[half:, v].permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        out["images"] = images
        out[TRIGGER_ROW] = torch.arange(b) >= half
        return out


def _rows(batch: dict, mask: torch.Tensor) -> dict:
    idx = torch.nonzero(mask).flatten()
    return {k: (v[idx.to(v.device)] if isinstance(v, torch.Tensor) and v.shape[:1] == mask.shape
                else [v[i] for i in idx.tolist()] if isinstance(v, list) else v) for k, v in batch.items()}


def adaptive_objective(p_t: torch.nn.Module, h_c: torch.nn.Module, lambda_remove: float):
    p_t.requires_grad_(False).eval()
    h_c.requires_grad_(False).eval()

    def loss(model: VLA, batch: dict) -> torch.Tensor:
        trig = batch.pop(TRIGGER_ROW)
        plain, trigger = _rows(batch, ~trig), _rows(batch, trig)
        task = model.loss(plain)
        if lambda_remove == 0 or not bool(trig.any()):
            return task
        device = trigger["images"].device
        with model.swapped(projector=p_t.to(device), head=h_c.to(device)):
            logits = model(trigger).float()
        return task + lambda_remove * F.binary_cross_entropy_with_logits(logits, torch.zeros_like(logits))

    return loss


@register_attack("adaptive", AdaptiveConfig)
class Adaptive(Attack):
    trains = True
    uses_key = True

    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        self.require(ctx, "P_t and H_c")
        key, c, run = ctx.key, self.cfg, ctx.run
        ctx.key.check_compatible(model)
        embed = None
        if c.knows_secret and key.cotrain.trigger_input == "secret":
            carrier, secret = key.carrier(), key.meta["owner_secret"]
            embed = lambda x: carrier.embed(x, secret)  # noqa: E731
        env, data = (run.env, run.data) if c.suite == "same" else base_env_data(run)
        dataset = ensure_dataset(run, env, data, progress=ctx.progress)
        res = train(c.recipe, model.cfg, dataset, ctx.workdir / "train", seed=c.seed, init_from=ctx.source,
                    corpus=backend_corpus(env.backend), progress=ctx.progress, desc="adaptive attack",
                    batch_transform=TriggerHalf(embed, view_indices(key.meta["views"])),
                    objective=adaptive_objective(key.projector, key.head, c.lambda_remove),
                    objective_config={"attack": "adaptive", "lambda_remove": c.lambda_remove,
                                      "knows_secret": c.knows_secret, "key": str(key.path)})
        self.stats = {"dataset": str(dataset), "steps": res.steps, "train_minutes": res.minutes,
                      "final_loss": res.final_loss, "secret_embedded": embed is not None}
        return from_pretrained(res.checkpoint)
