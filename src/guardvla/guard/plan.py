"""The models a GuardVLA run trains, by role, each with its own seed and the same recipe.

Roles (what each model is for and who may see it):

=====================  ==========================================================  =========================
role                   what it is                                                  used by
=====================  ==========================================================  =========================
watermarked            owner's secret in every training frame (Eq. 3)              co-training (positive)
clean                  plain data (Eq. 4)                                          co-training (negative)
noise                  a random other secret per frame (Eq. 5)                     co-training (negative)
null-clean/null-noise  as clean/noise, other seeds                                 calibration of tau_wic only
heldout-clean/-noise   as clean/noise, other seeds                                 verification only
other-owner            another owner's secret (and its own key)                    verification only
base                   the common starting checkpoint, untouched                   verification (co-training
                                                                                   with plan.base_negative)
heldout-watermarked    owner's secret, another seed (diagnostic)                   verification only
placebo                clean, another seed; the positive of a placebo co-training  diagnostic
decoy                  one fixed secret of an unrelated owner each                 co-training (negative)
null-decoy             as decoy, other secrets and seeds                           calibration of tau_wic only
heldout-decoy          as decoy, other secrets and seeds                           verification only
=====================  ==========================================================  =========================

Decoys are innocent models watermarked the owner's way with someone else's fixed secret: the innocent models
closest to the protected one. The secrets of all decoys differ from each other and are at least
``DECOY_MIN_HAMMING`` bits from the owner's secrets (``guard.owner_secrets``) and the other owner's.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

from guardvla.config import ConfigError
from guardvla.configs.guard import GuardConfig

COTRAIN_ROLES = ("watermarked", "clean", "noise", "decoy")
NULL_ROLES = ("null-clean", "null-noise", "null-decoy")
HELDOUT_ROLES = ("heldout-clean", "heldout-noise", "other-owner", "base", "heldout-decoy", "heldout-watermarked",
                 "placebo")
NEGATIVE_ROLES = ("clean", "noise", "decoy")
"""Roles whose models are the co-training negatives of the owner's key (and of the other owner's)."""
DECOY_MIN_HAMMING = 2


_SEED_OFFSET = {"watermarked": 0, "clean": 100, "noise": 200, "null-clean": 300, "null-noise": 400,
                "heldout-clean": 500, "heldout-noise": 600, "other-owner": 700, "base": 0,
                "heldout-watermarked": 800, "placebo": 900, "decoy": 1000, "null-decoy": 1100,
                "heldout-decoy": 1200}


@dataclass(frozen=True)
class ModelSpec:
    name: str
    role: str
    mode: str
    """Data the model is trained on: 'clean', 'owner' (a fixed secret) or 'noise'."""
    secret: str
    """The fixed secret of an 'owner' model (the owner's, the other owner's or a decoy's); '' otherwise."""
    seed: int

    @property
    def trained(self) -> bool:
        return self.role != "base"


DECOY_ROLES = ("decoy", "null-decoy", "heldout-decoy")


def _apart(secret: str, taken: list[str]) -> bool:
    """Whether ``secret`` is at least DECOY_MIN_HAMMING bits from every secret in ``taken``."""
    return all(sum(a != b for a, b in zip(secret, t)) >= DECOY_MIN_HAMMING for t in taken)


def decoy_secret(guard: GuardConfig, role: str, index: int, run_seed: int = 0) -> str:
    """The secret of the ``index``-th (0-based) decoy of ``role``: distinct across all decoys, at least
    DECOY_MIN_HAMMING bits from the owner's secrets and the other owner's, and fixed by the run seed, the role and
    the index alone (the roles take turns in one seeded order, so growing one role never changes another's)."""
    length = len(guard.owner_secret)
    taken = [s for s in (*guard.owner_secrets, guard.plan.other_owner) if s]
    pool = [format(i, f"0{length}b") for i in range(2 ** length)]
    pool = [s for s in pool if _apart(s, taken)]
    random.Random(run_seed).shuffle(pool)
    slot = index * len(DECOY_ROLES) + DECOY_ROLES.index(role)
    if slot >= len(pool):
        raise ConfigError(f"guard.plan: too many decoys: {length}-bit secrets leave {len(pool)} at least "
                          f"{DECOY_MIN_HAMMING} bits from {' and '.join(map(repr, taken))}, "
                          f"{len(pool) // len(DECOY_ROLES)} per decoy role")
    return pool[slot]


def model_plan(guard: GuardConfig, run_seed: int = 0) -> list[ModelSpec]:
    """Every model of a full run, in training order (co-training models first). Seeds are distinct."""
    p = guard.plan
    rows: list[tuple[str, str, str, str]] = [("watermarked", "watermarked", "owner", guard.owner_secret)]
    rows += [(f"clean-{i + 1}", "clean", "clean", "") for i in range(p.clean)]
    rows += [(f"noise-{i + 1}", "noise", "noise", "") for i in range(p.noise)]
    rows += [(f"decoy-{i + 1}", "decoy", "owner", decoy_secret(guard, "decoy", i, run_seed)) for i in range(p.decoy)]
    rows += [(f"null-clean-{i + 1}", "null-clean", "clean", "") for i in range(p.null_clean)]
    rows += [(f"null-noise-{i + 1}", "null-noise", "noise", "") for i in range(p.null_noise)]
    rows += [(f"null-decoy-{i + 1}", "null-decoy", "owner", decoy_secret(guard, "null-decoy", i, run_seed))
             for i in range(p.null_decoy)]
    rows += [(f"heldout-clean-{i + 1}", "heldout-clean", "clean", "") for i in range(p.heldout_clean)]
    rows += [(f"heldout-noise-{i + 1}", "heldout-noise", "noise", "") for i in range(p.heldout_noise)]
    if p.other_owner:
        rows.append(("other-owner", "other-owner", "owner", p.other_owner))
    rows.append(("base", "base", "clean", ""))
    rows += [(f"heldout-decoy-{i + 1}", "heldout-decoy", "owner", decoy_secret(guard, "heldout-decoy", i, run_seed))
             for i in range(p.heldout_decoy)]
    if p.heldout_watermarked:
        rows.append(("heldout-watermarked", "heldout-watermarked", "owner", guard.owner_secret))
    if p.placebo:
        rows.append(("placebo", "placebo", "clean", ""))
    count: dict[str, int] = {}
    specs = []
    for n, r, m, s in rows:  # the seed depends on the role and the index within it, never on the other counts
        count[r] = count.get(r, 0) + 1
        specs.append(ModelSpec(n, r, m, s, seed=run_seed * 10_000 + _SEED_OFFSET[r] + count[r]))
    return specs


def select(plan: list[ModelSpec], roles: tuple[str, ...] | list[str]) -> list[ModelSpec]:
    return [m for m in plan if m.role in roles]


def extra_secrets(guard: GuardConfig, count: int, seed: int = 0) -> tuple[str, ...]:
    """``count`` secrets for the owner's further keys (``guard.imprint.extra_secrets``), each at least
    DECOY_MIN_HAMMING bits from the owner's, the other owner's and each other, fixed by ``seed`` alone."""
    length = len(guard.owner_secret)
    taken = [s for s in (guard.owner_secret, guard.plan.other_owner) if s]
    pool = [format(i, f"0{length}b") for i in range(2 ** length)]
    random.Random(f"extra-secrets:{seed}").shuffle(pool)
    out: list[str] = []
    for s in pool:
        if len(out) == count:
            break
        if _apart(s, taken + out):
            out.append(s)
    if len(out) < count:
        raise ConfigError(f"{length}-bit secrets leave only {len(out)} further owner secrets at least "
                          f"{DECOY_MIN_HAMMING} bits apart, not {count}")
    return tuple(out)
