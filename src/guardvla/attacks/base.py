"""The Attack interface: what an infringer does to a released model after release, ``apply(model, ctx) -> model``.

Every attack has a config dataclass (``AttackConfig`` subclass, validated, saved beside the attacked checkpoint in
``attack.json``) and a class registered under its name (guardvla/attacks/__init__.py). ``run_attack`` loads the
source checkpoint, applies the attack with the config's seed, and writes ``<out>/final`` (the attacked model) and
``<out>/attack.json`` (what was done to what); a finished attack with the same inputs is reused.
"""

from __future__ import annotations

import abc
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
import torch.nn as nn

from guardvla.config import Config, GuardVLAError
from guardvla.io import weights_identity
from guardvla.models import VLA
from guardvla.run.pipeline import backend_corpus, base_env_data, ensure_dataset


@dataclass(frozen=True)
class AttackConfig(Config):
    """Fields every attack has; each attack's folder subclasses it with its own."""

    seed: int = 0

    def validate(self) -> None:
        self._check(self.seed >= 0, "seed", "must be >= 0")


@dataclass(frozen=True)
class RemovalConfig(AttackConfig):
    """Fields of a training attack that adds a removal loss, weighted ``lambda_remove``, to the task's on clean data
    of ``suite`` ('same': the run's tasks; 'base': the base suite's)."""

    lambda_remove: float = 1.0
    suite: str = "same"

    def validate(self) -> None:
        super().validate()
        self._check(self.lambda_remove >= 0, "lambda_remove", "must be >= 0")
        self._check(self.suite in ("same", "base"), "suite", "must be 'same' or 'base'")


@dataclass
class AttackContext:
    """What an attack may use besides the model: the run config (data, recipe) for training attacks, and the
    owner's key only for white-box attacks that assume the attacker holds P_t and H_c."""

    run: Any = None
    key: Any = None
    progress: bool = False
    source: Path | None = None
    """The attacked checkpoint's folder (set by ``run_attack``)."""
    workdir: Path | None = None
    """A folder of the attack's own (training attacks keep their checkpoints there; set by ``run_attack``)."""


class Attack(abc.ABC):
    name: ClassVar[str] = ""
    trains: ClassVar[bool] = False
    """Whether the attack trains (needs ``ctx.run``'s data); weight-space attacks do not."""
    uses_key: ClassVar[bool] = False
    """Whether the attack reads the owner's key (white-box): its record names the key's trigger digest, so an
    attacked model made against another key is not reused."""

    def __init__(self, cfg: AttackConfig):
        self.cfg = cfg

    def unavailable(self) -> str | None:
        """Why this attack cannot run on this machine (an optional dependency missing), or None."""
        return None

    def require(self, ctx: AttackContext, holds: str) -> None:
        """One-line errors for a training attack on the key (``holds``: what the attacker is assumed to hold)
        that lacks the key, the run config or the source checkpoint."""
        if ctx.key is None:
            raise GuardVLAError(f"the {self.name} attack needs the owner's key (it assumes the attacker holds {holds})")
        if ctx.run is None or ctx.source is None or ctx.workdir is None:
            raise GuardVLAError(f"the {self.name} attack needs the run config (its data) and the source checkpoint")

    @abc.abstractmethod
    def apply(self, model: VLA, ctx: AttackContext) -> VLA:
        """Return the attacked model (``model`` may be changed in place). Weight-space attacks run under
        ``torch.no_grad()``; ``self.stats`` (a dict), if set, goes into attack.json."""


def linear_layers(model: nn.Module) -> dict[str, nn.Linear]:
    """Every nn.Linear of the model (vision, projector, LLM, action head), by name."""
    return {n: m for n, m in model.named_modules() if isinstance(m, nn.Linear)}


def generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed))


def timed_apply(attack: Attack, model: VLA, ctx: AttackContext) -> tuple[VLA, float]:
    t0 = time.time()
    out = attack.apply(model, ctx)
    return out, time.time() - t0


RECORDED_SINCE = ("source_weights",)
"""Fields of an attack record added later: a finished attack whose record predates them is still reused."""


def attack_record(attack: Attack, source: Path, key: Any = None) -> dict[str, Any]:
    """What an attacked model was made from: the attack and its config, the source checkpoint (its path and its
    weights' identity, so a model retrained in place is attacked again) and, for attacks that read it, the key."""

    rec = {"kind": attack.name, "config": attack.cfg.to_dict(), "source": str(Path(source).resolve()),
           "source_weights": weights_identity(source)}
    if attack.uses_key and key is not None:
        rec["key"] = key_id(key)
    return rec


def key_id(key: Any) -> str:
    """A saved key's trigger digest; an unsaved one's, from its modules' tensors and what its trigger input is
    made of (the same fields the trigger digest covers)."""
    if key.path is not None:
        return key.trigger_digest
    h = hashlib.sha256(json.dumps(key.trigger_input_spec, sort_keys=True).encode())
    for module in (key.projector, key.head):
        for name, t in module.state_dict().items():
            h.update(name.encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def training_data(ctx: AttackContext, suite: str, what: str):
    """(dataset folder, instruction corpus, env config) of a training attack, after checking its context."""

    if ctx.run is None or ctx.source is None or ctx.workdir is None:
        raise GuardVLAError(f"the {what} attack needs the run config (its data) and the source checkpoint")
    env, data = (ctx.run.env, ctx.run.data) if suite == "same" else base_env_data(ctx.run)
    return ensure_dataset(ctx.run, env, data, progress=ctx.progress), backend_corpus(env.backend), env
