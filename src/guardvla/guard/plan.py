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
from guardvla.runconfig.guard import GuardConfig

@dataclass(frozen=True)
class Role:
    """What a role's models are and who may see them: the one table studies filter on (``roles_where``)."""

    name: str
    use: str
    """'cotrain' (the key's co-training), 'null' (calibration of tau_wic only), 'heldout' (verification only) or
    'diagnostic' (verification only, a check of the method rather than an innocent suspect)."""
    data: str
    """What its models are trained on: 'clean', 'owner' (one fixed secret) or 'noise' (ModelSpec.mode)."""
    seed_offset: int
    with_secret: bool = False
    """Trained with the owner's secret: a COPY is right. Every other role is innocent: a COPY is a false claim."""
    negative: bool = False
    """A co-training negative of the owner's key (and of the other owner's)."""
    trained: bool = True
    """False for the base: the common start, untouched."""
    decoy: bool = False

    @property
    def innocent(self) -> bool:
        return not self.with_secret


ROLE_TABLE: dict[str, Role] = {r.name: r for r in (  # in training order (decoy_secret reads the decoys' order)
    Role("watermarked", "cotrain", "owner", 0, with_secret=True),
    Role("clean", "cotrain", "clean", 100, negative=True),
    Role("noise", "cotrain", "noise", 200, negative=True),
    Role("decoy", "cotrain", "owner", 1000, negative=True, decoy=True),
    Role("null-clean", "null", "clean", 300),
    Role("null-noise", "null", "noise", 400),
    Role("null-decoy", "null", "owner", 1100, decoy=True),
    Role("heldout-clean", "heldout", "clean", 500),
    Role("heldout-noise", "heldout", "noise", 600),
    Role("other-owner", "heldout", "owner", 700),
    Role("base", "heldout", "clean", 0, trained=False),
    Role("heldout-decoy", "heldout", "owner", 1200, decoy=True),
    Role("heldout-watermarked", "diagnostic", "owner", 800, with_secret=True),
    Role("placebo", "diagnostic", "clean", 900),
)}


def roles_where(**where) -> tuple[str, ...]:
    """The roles whose properties match ``where`` (a value, or a tuple of allowed values), in ROLE_TABLE's order:
    ``roles_where(use="null")``, ``roles_where(innocent=True, use=("null", "heldout"))``."""
    unknown = [k for k in where if not hasattr(ROLE_TABLE["watermarked"], k)]
    if unknown:
        raise ValueError(f"roles_where(): no role property {unknown[0]!r}")

    def ok(r: Role) -> bool:
        return all(getattr(r, k) in (v if isinstance(v, tuple) else (v,)) for k, v in where.items())
    return tuple(n for n, r in ROLE_TABLE.items() if ok(r))


COTRAIN_ROLES = roles_where(use="cotrain")
NULL_ROLES = roles_where(use="null")
HELDOUT_ROLES = roles_where(use=("heldout", "diagnostic"))
"""Every role seen by verification alone."""
NEGATIVE_ROLES = roles_where(negative=True)
"""Roles whose models are the co-training negatives of the owner's key (and of the other owner's)."""
DECOY_ROLES = roles_where(decoy=True)
DECOY_MIN_HAMMING = 2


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
        return ROLE_TABLE[self.role].trained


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
        specs.append(ModelSpec(n, r, m, s, seed=run_seed * 10_000 + ROLE_TABLE[r].seed_offset + count[r]))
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
