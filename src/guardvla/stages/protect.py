"""Phase I, safe fine-tuning: every model of the plan from the same start with the same recipe (Eqs. 3-5).

Each model writes to ``<run>/models/<name>/`` (the trainer's layout: resumable, ``final/`` when done). A model
can be trained on its own (``guardvla protect --only clean-1``), so the variants can run on separate GPUs at once.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from guardvla.carriers import create_carrier
from guardvla.carriers.secrets import eligible_noise_secrets, parse_message
from guardvla.carriers.transform import SecretTransform
from guardvla.config import GuardVLAError, apply_overrides
from guardvla.runconfig import RunConfig
from guardvla.guard.imprint import (ImprintTransform, imprint_key, imprint_objective, key_digest, keyed_head,
                                    view_indices)
from guardvla.guard.commitment import FILE as COMMITMENT
from guardvla.guard.commitment import commit, key_hash
from guardvla.guard.commitment import load as load_commitment
from guardvla.guard.commitment import save as save_commitment
from guardvla.guard.plan import ModelSpec, model_plan
from guardvla.io import atomic_write_json, sha256_file
from guardvla.models import checkpoint_model_config, external_layout, from_pretrained
from guardvla.models.vision import build_vision
from guardvla.run.layout import RunLayout
from guardvla.run.ownership import resolve_secrets
from guardvla.run.pipeline import backend_corpus, dataset_dir, ensure_dataset, resolve_init, run_dir
from guardvla.training.trainer import train


def models_dir(cfg: RunConfig) -> Path:
    return RunLayout.of(cfg).models


def secret_transform(cfg: RunConfig, spec: ModelSpec) -> SecretTransform | None:
    """The batch transform that makes a model's training data: clean, a fixed secret, or noise secrets."""
    if spec.mode == "clean":
        return None
    carrier = create_carrier(cfg.guard.carrier, cfg.guard.carrier_config())
    owner = parse_message(cfg.guard.owner_secret, carrier.cfg.message_bits)
    if spec.mode == "owner":
        return SecretTransform(carrier, "owner", parse_message(spec.secret, carrier.cfg.message_bits),
                               views=cfg.guard.views)
    pool = eligible_noise_secrets(owner, cfg.guard.noise_min_hamming)
    return SecretTransform(carrier, "noise", owner, pool, views=cfg.guard.views)


def imprint_objective_for(cfg: RunConfig, spec: ModelSpec, init: Path | None = None):
    """(batch transform, objective, its description) of a keyed-head model, or None for the paper's recipe.
    ``init`` is the starting checkpoint, whose V the imprint's anchor keeps the ordinary frames' features at."""
    imp = cfg.guard.imprint
    if imp.method == "none" or spec.mode != "owner":
        return None

    carrier = create_carrier(cfg.guard.carrier, cfg.guard.carrier_config())
    bits = carrier.cfg.message_bits
    secret = parse_message(spec.secret, bits)
    # the owner's models carry every owner secret (several keys per release); decoys and the other owner one
    extra = list(imp.extra_secrets) if spec.secret == cfg.guard.owner_secret else []
    carried = [parse_message(s, bits) for s in extra]
    others = [o for o in eligible_noise_secrets(secret, cfg.guard.noise_min_hamming) if o not in carried]
    vision_dim = build_vision(cfg.model).out_dim
    keys = [imprint_key(imp.key, run_dir(cfg), s, cfg.guard.owner_secret) for s in [spec.secret, *extra]]
    heads = [keyed_head(s, imp.seed, vision_dim, imp.hidden, k) for s, k in zip([spec.secret, *extra], keys)]
    key = keys[0]
    own = [cfg.guard.carrier_of(s) for s in extra] if imp.extra_carriers else []  # each extra secret's carrier
    transform = ImprintTransform(carrier, secret, others, view_indices(cfg.guard.views), imp.other_fraction,
                                 imp.pairs, extra=carried, cross_fraction=imp.cross_fraction,
                                 carriers=[create_carrier(n, c) for n, c in own])
    anchor_vision = None
    if imp.anchor > 0:
        if init is None:
            raise GuardVLAError("guard.imprint.anchor > 0 needs a starting checkpoint (guard.init is 'scratch')")
        anchor_vision = from_pretrained(init).vision
    objective = imprint_objective(heads if extra else heads[0], imp.weight, imp.margin, imp.anchor, anchor_vision,
                                  imp.anchor_on)
    # the trainer's config record names the keys' digests (they decide resumption), never the keys themselves;
    # runs made before extra secrets keep their old record
    record = {k: v for k, v in imp.to_dict().items()
              if k != "key" and not (k in ("extra_secrets", "cross_fraction") and not extra)
              and not (k == "extra_carriers" and not (extra and imp.extra_carriers))}
    if key:
        record["key"] = key_digest(key)
    if extra:
        record["extra_secrets"] = extra
        record["extra"] = [{"secret": s, "key": key_digest(k) if k else ""} for s, k in zip(extra, keys[1:])]
        for e, (name, ccfg) in zip(record["extra"], own):
            e.update(carrier=name, carrier_config=ccfg.to_dict())
    return transform, objective, {**record, "secret": spec.secret,
                                                            "carrier": cfg.guard.carrier,
                                                            "carrier_config": carrier.cfg.to_dict()}


def model_path(cfg: RunConfig, spec: ModelSpec, init: Path | None) -> Path:
    """Where a model's checkpoint is (the base role is the starting checkpoint itself)."""
    if spec.role == "base":
        if init is None:
            raise GuardVLAError("the 'base' role needs a starting checkpoint (guard.init is 'scratch')")
        return init
    return RunLayout.of(cfg).model(spec.name) / "final"


def variant_model_config(cfg: RunConfig, init: Path | None):
    """The model config the variants train with: the run's, or, when ``guard.init`` is a checkpoint in a
    published layout (an OpenVLA-OFT folder), the one its files imply (its sizes are not the preset's)."""

    if init is not None and external_layout(init) is not None:
        return checkpoint_model_config(init)  # from the files' headers: no weights are loaded
    return cfg.model


def train_model(cfg: RunConfig, spec: ModelSpec, init: Path | None, dataset: Path, progress: bool = True) -> dict:
    if not spec.trained:
        return {"name": spec.name, "role": spec.role, "checkpoint": str(init), "minutes": 0.0}
    imprint = imprint_objective_for(cfg, spec, init)
    transform, objective, objective_config = imprint if imprint else (secret_transform(cfg, spec), None, None)
    res = train(cfg.guard.recipe, variant_model_config(cfg, init), dataset, RunLayout.of(cfg).model(spec.name), seed=spec.seed,
                init_from=init, corpus=backend_corpus(cfg.env.backend), batch_transform=transform,
                progress=progress, desc=spec.name, objective=objective, objective_config=objective_config)
    return {"name": spec.name, "role": spec.role, "mode": spec.mode, "secret": spec.secret, "seed": spec.seed,
            "checkpoint": str(res.checkpoint), "steps": res.steps, "minutes": res.minutes,
            "steps_per_second": res.steps_per_second, "final_loss": res.final_loss}


def same_inputs(cfg: RunConfig, dataset_given: bool = True, init_given: bool = True) -> RunConfig:
    """``cfg`` with the dataset and start its run's models were trained on (protect.json): a later command given
    no --dataset or --init takes protect's; one given others is refused by name (its key and thresholds would
    mix models of two recipes)."""
    rec_path = RunLayout.of(cfg).protect_record
    if not rec_path.is_file():
        return cfg
    rec = json.loads(rec_path.read_text())
    adopt = [f"data.path={rec['data_path']}"] if not dataset_given and rec.get("data_path") else []
    adopt += [f"guard.init={rec['guard_init']}"] if not init_given and rec.get("guard_init") else []
    cfg = apply_overrides(cfg, adopt) if adopt else cfg
    have = Path(cfg.data.path) if cfg.data.path else dataset_dir(cfg, cfg.env, cfg.data)
    want, init = rec.get("dataset"), rec.get("guard_init", (rec.get("init") or {}).get("init"))
    if want and Path(want).resolve() != have.resolve():
        raise GuardVLAError(f"run {cfg.name} was protected on the dataset {want}; this command reads {have}: give "
                            f"it the same --dataset as protect")
    if init and init != cfg.guard.init:
        raise GuardVLAError(f"run {cfg.name} was protected from --init {init}; this command has {cfg.guard.init}: "
                            f"give it the same --init as protect")
    return cfg


RELEASES = {"watermarked": COMMITMENT, "other-owner": "commitment-other-owner.json"}
"""The plan's releases, each committed to by its owner: the owner's watermarked model, and the other owner's
model (a second party of the simulation, with its own key): runs/<run>/<file>."""


def release_imprint_keys(cfg: RunConfig, model: str = "watermarked") -> list[str]:
    """The imprint keys of a release's secrets (the owner's: guard.owner_secrets; the other owner's: its one
    secret); none for a keyless imprint."""
    if not cfg.guard.imprint.key:
        return []
    secrets = cfg.guard.owner_secrets if model == "watermarked" else (cfg.guard.plan.other_owner,)
    keys = [imprint_key(cfg.guard.imprint.key, run_dir(cfg), s, cfg.guard.owner_secret, draw=False)
            for s in secrets if s]
    return [k for k in keys if k]


def commit_releases(cfg: RunConfig) -> dict[str, Any]:
    """commit_release for each release of the plan whose model exists."""
    return {m: rec for m in RELEASES if (rec := commit_release(cfg, m)) is not None}


def commit_release(cfg: RunConfig, model: str = "watermarked") -> dict[str, Any] | None:
    """A release's commitment (runs/<run>/commitment.json for the owner's, guard/commitment.py), made as soon as
    its model exists: the imprint keys of its secrets and its weights, signed and dated. One that names the same
    keys and weights is kept as it is (its time is what counts). Returns its record (None: the model is not
    trained yet, or there is no imprint key to commit to)."""
    weights = RunLayout.of(cfg).model(model) / "final"
    keys = release_imprint_keys(cfg, model)
    if not keys or not (weights / "model.safetensors").is_file():
        return None
    path = run_dir(cfg) / RELEASES[model]
    if path.is_file():
        old = load_commitment(path)
        if set(old.imprint_keys) == {key_hash(k) for k in keys} and old.weights_sha256 == sha256_file(
                weights / "model.safetensors") and old.signed():
            return {"path": str(path), "line": old.line(), "made": False}
    made = commit(keys, weights)
    save_commitment(made, path)
    if model == "watermarked":
        print(f"commitment made; publish this line with the release (model card, release notes):\n  {made.line()}",
              file=sys.stderr, flush=True)  # stdout stays the command's JSON
    return {"path": str(path), "line": made.line(), "made": True}


def protect(cfg: RunConfig, only: list[str] | None = None, roles: tuple[str, ...] | None = None,
            progress: bool = True) -> dict[str, Any]:
    """Train the plan's models (or those named in ``only`` / with a role in ``roles``); finished ones are reused."""
    cfg = resolve_secrets(cfg)
    plan = model_plan(cfg.guard, cfg.seed)
    if only:
        unknown = [n for n in only if n not in {m.name for m in plan}]
        if unknown:
            raise GuardVLAError(f"no model {unknown} in the plan (it has {[m.name for m in plan]})")
        plan = [m for m in plan if m.name in only]
    if roles is not None:
        plan = [m for m in plan if m.role in roles]
    out = run_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    cfg.save(out / "config.json")
    t0 = time.time()
    dataset = ensure_dataset(cfg, progress=progress)
    init, init_record = resolve_init(cfg, progress)
    rows = [train_model(cfg, m, init, dataset, progress) for m in plan]
    committed = commit_releases(cfg)
    record = {"commitments": committed, "init": init_record, "dataset": str(dataset), "data_path": cfg.data.path, "guard_init": cfg.guard.init,
              "models": rows, "minutes": (time.time() - t0) / 60}
    # protect.json keeps one row per model over every call (variants may be trained by separate commands)
    old = json.loads((out / "protect.json").read_text()) if (out / "protect.json").is_file() else {}
    merged = {r["name"]: r for r in old.get("models", [])} | {r["name"]: r for r in rows}
    atomic_write_json(out / "protect.json", {**record, "models": list(merged.values())})
    return record
