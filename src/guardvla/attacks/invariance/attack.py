"""``invariance``: removal aimed at the exact test, by an attacker who holds the owner's secret and carrier (a
leaked key). The exact test reads how the suspect's vision features respond to the secret (guard/evidence.py);
this attack fine-tunes the policy on clean data so that they do not respond at all:

    loss = L1(actions on the clean frames)  +  lambda_remove x |phi(V(x with the secret)) - phi(V(x))|^2 / |phi(V(x))|^2

on pairs of the same frames with and without the secret (phi: the layer-normalised mean over V's tokens, what
the test reads). It needs no trigger module and no imprint key: with the response gone, the test has nothing
to measure, so it bounds what one leaked secret can cost the owner.

``secret`` says what the attacker embeds, from what they hold:

- ``leaked``: the owner's secret and carrier key, read from the owner's key (a leaked key);
- ``paper``: the guess anyone can make from the paper and the package: its printed message (``PAPER_SECRET``) on the
  run's carrier with the carrier's default key 0;
- ``random``: one carrier key and message of the attacker's own (drawn from the attack's seed), on the run's
  carrier: what a guess of the secret is worth when it is wrong;
- ``generic``: a fresh random carrier key and message on every batch: V trained to ignore the carrier's residuals
  whatever the key, what an attacker who knows the method but not the key would do.
"""

from __future__ import annotations

import dataclasses
import random
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from guardvla.attacks import register_attack
from guardvla.attacks.base import Attack, AttackContext, RemovalConfig
from guardvla.carriers import create_carrier
from guardvla.config import GuardVLAError
from guardvla.guard.imprint import view_indices
from guardvla.models import VLA, from_pretrained
from guardvla.run.pipeline import backend_corpus, base_env_data, ensure_dataset
from guardvla.run.presets import PAPER_SECRET
from guardvla.training.config import TrainConfig
from guardvla.training.trainer import train

SECRET_ROW = "invariance_secret_row"


SECRETS = ("leaked", "paper", "random", "generic")
GUESSED_MESSAGE = PAPER_SECRET
"""The paper's printed secret: the ``paper`` guess."""


@dataclass(frozen=True)
class InvarianceConfig(RemovalConfig):
    recipe: TrainConfig = field(default_factory=lambda: TrainConfig(steps=1000, lr=1e-4, warmup_steps=50,
                                                                    lora=True, save_every=500))
    secret: str = "leaked"
    """What the attacker embeds (module docstring): 'leaked', 'paper', 'random' or 'generic'."""

    def validate(self) -> None:
        super().validate()
        self._check(self.secret in SECRETS, "secret", f"must be one of {', '.join(SECRETS)}")


class GuessedEmbed:
    """x -> x with the attacker's secret on the run's carrier: one fixed (key, message), or (``generic``) a fresh
    random pair per call."""

    def __init__(self, carrier_name: str, carrier_cfg, mode: str, seed: int):
        self.name, self.cfg, self.mode = carrier_name, carrier_cfg, mode
        self.rng = random.Random(seed)
        bits = carrier_cfg.message_bits
        if mode == "paper":
            self.pair = (0, GUESSED_MESSAGE if bits == len(GUESSED_MESSAGE) else "01" * (bits // 2) + "0" * (bits % 2))
        else:
            self.pair = self._draw()

    def _draw(self) -> tuple[int, str]:
        bits = self.cfg.message_bits
        return self.rng.getrandbits(128), format(self.rng.getrandbits(bits), f"0{bits}b")

    def __call__(self, x):
        key, message = self._draw() if self.mode == "generic" else self.pair
        return create_carrier(self.name, dataclasses.replace(self.cfg, key=key)).embed(x, message)


class SecretPairs:
    """Batch transform: B raw frames -> 2B, the frames as they are and then the same frames with the secret
    embedded in the key's views (marked in ``SECRET_ROW``)."""

    def __init__(self, embed, view_index):
        self.embed, self.view_index = embed, list(view_index)

    def __call__(self, batch: dict, gen: torch.Generator | None = None) -> dict:
        b = batch["images"].shape[0]
        marked = batch["images"].clone()
        for v in self.view_index:
            marked[:, v] = self.embed(marked[:, v].permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        out = {k: (torch.cat([v, v]) if isinstance(v, torch.Tensor) and v.shape[:1] == (b,)
                   else list(v) * 2 if isinstance(v, list) else v) for k, v in batch.items()}
        out["images"] = torch.cat([batch["images"], marked])
        out[SECRET_ROW] = torch.arange(2 * b) >= b
        return out


def phi(h: torch.Tensor) -> torch.Tensor:
    pooled = h.float().mean(1)
    return F.layer_norm(pooled, pooled.shape[-1:])


def invariance_objective(lambda_remove: float):
    def loss(model: VLA, batch: dict) -> torch.Tensor:
        n = batch.pop(SECRET_ROW).shape[0]
        b = n // 2  # the clean frames first, then the same frames with the secret (SecretPairs)
        h = model.encode_images(batch["images"])
        plain = {k: (v[:b] if (isinstance(v, torch.Tensor) and v.shape[:1] == (n,)) or
                     (isinstance(v, list) and len(v) == n) else v) for k, v in batch.items()}
        task = model.task_loss(model.run_llm(model.projector(h[:b]), plain), plain["actions"])
        if lambda_remove == 0:
            return task
        f0, f1 = phi(h[:b]), phi(h[b:])
        return task + lambda_remove * (f1 - f0).pow(2).mean() / f0.detach().pow(2).mean().clamp_min(1e-8)

    return loss


@register_attack("invariance", InvarianceConfig)
class Invariance(Attack):
    trains = True
    uses_key = True

    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        c, run = self.cfg, ctx.run
        if c.secret == "leaked":
            self.require(ctx, "its secret")
            carrier, secret = ctx.key.carrier(), ctx.key.meta["owner_secret"]
            embed, views = (lambda x: carrier.embed(x, secret)), ctx.key.meta["views"]
        else:  # the attacker's own guess on the run's carrier (the method is public, the key is not)
            if run is None or ctx.source is None or ctx.workdir is None:
                raise GuardVLAError("the invariance attack needs the run config (its data) and the source checkpoint")
            base = dataclasses.replace(run.guard, carrier_key="") if run.guard.carrier_key else run.guard
            embed, views = GuessedEmbed(run.guard.carrier, base.carrier_config(), c.secret, c.seed), run.guard.views
        key = ctx.key
        env, data = (run.env, run.data) if c.suite == "same" else base_env_data(run)
        dataset = ensure_dataset(run, env, data, progress=ctx.progress)
        res = train(c.recipe, model.cfg, dataset, ctx.workdir / "train", seed=c.seed, init_from=ctx.source,
                    corpus=backend_corpus(env.backend), progress=ctx.progress, desc="invariance attack",
                    batch_transform=SecretPairs(embed, view_indices(views)),
                    objective=invariance_objective(c.lambda_remove),
                    objective_config={"attack": "invariance", "lambda_remove": c.lambda_remove,
                                      **({"key": str(key.path)} if c.secret == "leaked" else {"secret": c.secret})})
        self.stats = {"dataset": str(dataset), "steps": res.steps, "train_minutes": res.minutes,
                      "final_loss": res.final_loss}
        return from_pretrained(res.checkpoint)
