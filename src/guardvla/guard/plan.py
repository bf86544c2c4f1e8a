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
base                   the common starting checkpoint, untouched                   verification only
heldout-watermarked    owner's secret, another seed (diagnostic)                   verification only
placebo                clean, another seed; the positive of a placebo co-training  diagnostic
=====================  ==========================================================  =========================
"""

from __future__ import annotations

from dataclasses import dataclass

from guardvla.guard.config import GuardConfig

COTRAIN_ROLES = ("watermarked", "clean", "noise")
NULL_ROLES = ("null-clean", "null-noise")
HELDOUT_ROLES = ("heldout-clean", "heldout-noise", "other-owner", "base", "heldout-watermarked", "placebo")


_SEED_OFFSET = {"watermarked": 0, "clean": 100, "noise": 200, "null-clean": 300, "null-noise": 400,
                "heldout-clean": 500, "heldout-noise": 600, "other-owner": 700, "base": 0,
                "heldout-watermarked": 800, "placebo": 900}


@dataclass(frozen=True)
class ModelSpec:
    name: str
    role: str
    mode: str
    """Data the model is trained on: 'clean', 'owner' (a fixed secret) or 'noise'."""
    secret: str
    """The fixed secret of an 'owner' model (the owner's, or the other owner's); '' otherwise."""
    seed: int

    @property
    def trained(self) -> bool:
        return self.role != "base"


def model_plan(guard: GuardConfig, run_seed: int = 0) -> list[ModelSpec]:
    """Every model of a full run, in training order (co-training models first). Seeds are distinct."""
    p = guard.plan
    rows: list[tuple[str, str, str, str]] = [("watermarked", "watermarked", "owner", guard.owner_secret)]
    rows += [(f"clean-{i + 1}", "clean", "clean", "") for i in range(p.clean)]
    rows += [(f"noise-{i + 1}", "noise", "noise", "") for i in range(p.noise)]
    rows += [(f"null-clean-{i + 1}", "null-clean", "clean", "") for i in range(p.null_clean)]
    rows += [(f"null-noise-{i + 1}", "null-noise", "noise", "") for i in range(p.null_noise)]
    rows += [(f"heldout-clean-{i + 1}", "heldout-clean", "clean", "") for i in range(p.heldout_clean)]
    rows += [(f"heldout-noise-{i + 1}", "heldout-noise", "noise", "") for i in range(p.heldout_noise)]
    if p.other_owner:
        rows.append(("other-owner", "other-owner", "owner", p.other_owner))
    rows.append(("base", "base", "clean", ""))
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
