"""The method's API over a run folder: co-train a key, calibrate it, verify suspects (GuardVLA's Phases II-III).

Run folder layout (``<output_dir>/<name>/``)::

    models/<model>/final/     every model of the plan (guard.protect)
    observed/<model>/         its benign-mode run: benign.json (SR) and queries.npz (trigger queries), and
                              scores-<digest>.npy, its per-query scores under each key that scored it
    key/                      the owner's ownership key (``key-<label>/`` for others, e.g. key-other-owner)
    calibration-attacks/<model>-<attack>-<digest>/
                              a null model the owner put through an attack (calibrate --null-attack): final/,
                              attack.json, observed/
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from guardvla.attacks import AttackContext, attack_config, attack_digest, create_attack, run_attack
from guardvla.carriers import carrier_class, create_carrier
from guardvla.config import GuardVLAError, apply_overrides, hash_view
from guardvla.runconfig import RunConfig
from guardvla.runconfig.guard import COTRAIN_SETTINGS
from guardvla.data import format as F
from guardvla.data.normalize import Normalizer
from guardvla.guard import thresholds as T
from guardvla.guard.commitment import FILE as COMMITMENT
from guardvla.guard.commitment import load as load_commitment
from guardvla.guard.evidence import evidence_spec
from guardvla.guard.imprint import imprint_key, key_digest, trained_key_digest, view_indices
from guardvla.guard.key import OwnershipKey, load_key, suite_id
from guardvla.guard.plan import NULL_ROLES, ModelSpec, model_plan
from guardvla.guard.trigger import Frames, concat_frames, cotrain, dataset_frames, with_secret
from guardvla.guard.verdict import Thresholds, Verdict
from guardvla.guard.verify import Observed, observe, score, verify
from guardvla.io import weights_identity
from guardvla.plugins import check_name
from guardvla.models import checkpoint_model_config, from_pretrained
from guardvla.models.base import architecture
from guardvla.models.vision import build_vision
from guardvla.run.layout import RunLayout
from guardvla.run.ownership import resolve_secrets, secret_strength
from guardvla.run.pipeline import base_env_data, ensure_dataset, resolve_init, run_dir
from guardvla.stages.protect import RELEASES, model_path

PAPER_RULE_WARNING = ("tau_wic was calibrated on models the trigger modules were trained on; their scores were "
                      "fitted to 0, so the false-claim rate on innocent models is understated")


def key_dir(cfg: RunConfig, label: str = "") -> Path:
    return RunLayout.of(cfg).key(label)


def with_cotrain(cfg: RunConfig, setting: str | None = None, **overrides: Any) -> RunConfig:
    """The run config with a named co-training setting (``paper``, ``default``) and field overrides applied."""
    import dataclasses

    cot = cfg.guard.cotrain
    if setting is not None:
        check_name("co-training setting", setting, COTRAIN_SETTINGS)
        cot = COTRAIN_SETTINGS[setting]
    cot = dataclasses.replace(cot, **overrides)
    return dataclasses.replace(cfg, guard=dataclasses.replace(cfg.guard, cotrain=cot))


def spec(cfg: RunConfig, name: str) -> ModelSpec:
    plan = {m.name: m for m in model_plan(cfg.guard, cfg.seed)}
    if name not in plan:
        raise GuardVLAError(f"no model {name!r} in the run's plan (it has {sorted(plan)})")
    return plan[name]


def checkpoint(cfg: RunConfig, name: str, init: Path | None) -> Path:
    path = model_path(cfg, spec(cfg, name), init)
    if not (path / "config.json").is_file():
        raise GuardVLAError(f"model {name!r} is not trained yet ({path}): run `guardvla protect --only {name}`")
    return path


def observed(cfg: RunConfig, name: str, init: Path | None, progress: bool = False) -> Observed:
    return observe(checkpoint(cfg, name, init), cfg, cache=RunLayout.of(cfg).observed(name), progress=progress,
                   desc=f"benign mode: {name}")


def _score_cache(cfg: RunConfig, name: str, key: OwnershipKey) -> Path:
    return RunLayout.of(cfg).scores(name, key.trigger_digest)


def scores(cfg: RunConfig, name: str, key: OwnershipKey, init: Path | None) -> np.ndarray:
    """A plan model's per-query scores under ``key``, cached beside its observations."""
    return score(checkpoint(cfg, name, init), key, observed(cfg, name, init), cache=_score_cache(cfg, name, key))


def verify_model(cfg: RunConfig, name: str, key: OwnershipKey, init: Path | None,
                 progress: bool = False) -> tuple[Verdict, np.ndarray]:
    """Algorithm 2 on a plan model, from its cached observations (and scores, when it was scored before)."""
    return verify(checkpoint(cfg, name, init), key, cfg, obs=observed(cfg, name, init, progress), name=name,
                  cache=_score_cache(cfg, name, key))


def link_models(src_cfg: RunConfig, dst_cfg: RunConfig, names: Sequence[str] | None = None,
                subs: Sequence[str] = ("models", "observed")) -> list[str]:
    """Symlink trained models and their benign-mode observations from ``src_cfg``'s run into ``dst_cfg``'s
    (``names``: those models, default all the source has), for a run that shares them (the same recipe and
    seeds); what the destination has already is kept. Returns the names linked."""
    import os

    out, src = run_dir(dst_cfg), run_dir(src_cfg)
    linked = []
    for sub in subs:
        folder = src / sub
        wanted = names if names is not None else sorted(d.name for d in folder.iterdir()) if folder.is_dir() else []
        for name in wanted:
            a, b = folder / name, out / sub / name
            if a.is_dir() and not b.exists():
                b.parent.mkdir(parents=True, exist_ok=True)
                b.symlink_to(os.path.relpath(a, b.parent))
                linked.append(name)
    return sorted(set(linked))


def negative_checkpoint(cfg: RunConfig, name: str, init: Path | None) -> tuple[Path, str]:
    """(checkpoint, kind) of a co-training negative: a model of the plan by name ('clean' ones are the triplet
    anchors), or a checkpoint folder given as a path (an innocent model the owner changed some way, e.g. a clean
    one fine-tuned hard: a negative, not an anchor)."""
    if "/" not in name:
        return checkpoint(cfg, name, init), "clean" if spec(cfg, name).mode == "clean" else "noise"
    path = Path(name)
    if not (path / "config.json").is_file():
        raise GuardVLAError(f"co-training negative {name!r}: no checkpoint there (config.json missing)")
    return path, "noise"


def cotrain_inputs(cfg: RunConfig, dataset: Path, secret: str, normalizer=None) -> tuple[Frames, Frames]:
    """Co-training frames (with ``secret`` embedded when the trigger input is 'secret') and the same frames plain;
    proprio normalised with ``normalizer`` (the models' statistics) or else the dataset's."""
    cc = cfg.guard.cotrain
    plain = dataset_frames(dataset, cc.frames, cc.seed, cfg.model.chunk_size, normalizer)
    if cc.base_frames:  # other scenes too: the base suite's demonstrations, as the run's models normalise them

        env, data = base_env_data(cfg)
        norm = Normalizer.from_stats(F.load_stats(dataset))
        other = dataset_frames(ensure_dataset(cfg, env, data), cc.base_frames, cc.seed + 1, cfg.model.chunk_size, norm)
        plain = concat_frames(plain, other)
    if cc.trigger_input != "secret":
        return plain, plain

    carrier = create_carrier(*cfg.guard.carrier_of(secret))
    return with_secret(plain, lambda x: carrier.embed(x, secret), view_indices(cfg.guard.views)), plain


def cotrain_digest(cfg: RunConfig, positive: str, negatives: Sequence[str], secret: str, init: Path | None,
                   dataset: Path | None = None) -> str:
    """Identifies what co-training a key reads: its settings, the secret and carrier, the frames' dataset and
    the weights of the positive and negative models (their files' sha256)."""

    cc = cfg.guard.cotrain
    name, carrier_cfg = cfg.guard.carrier_of(secret)
    what = {"cotrain": hash_view(cc.to_dict()), "secret": secret, "carrier": name,
            "carrier_config": carrier_cfg.to_dict(), "views": list(cfg.guard.views),
            "dataset": str(dataset or ensure_dataset(cfg, progress=False)), "chunk_size": cfg.model.chunk_size,
            "positive": [positive, weights_identity(checkpoint(cfg, positive, init))],
            "negatives": [[n, weights_identity(negative_checkpoint(cfg, n, init)[0])] for n in negatives]}
    if cc.base_frames:
        what["base_dataset"] = str(ensure_dataset(cfg, *base_env_data(cfg), progress=False))
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


def evidence_section(cfg: RunConfig, secret: str, init: Path | None, positive: Path) -> dict | None:
    """The key's exact-test section (guard/evidence.py) for the models trained with ``secret``: None unless the
    positive checkpoint ``positive`` was trained with a keyed-head imprint from the run's imprint key (its
    training record names the key's digest; keyless heads are fixed by a few bits: no secret). Nothing is drawn
    here: a key tests the subspace its model was trained on, or none."""

    imp = cfg.guard.imprint
    if imp.method != "keyed-head" or not imp.key:
        return None
    dim = build_vision(cfg.model).out_dim
    if imp.hidden >= dim:  # the head's row space is all of V's features: nothing to test
        warnings.warn(f"guard.imprint.hidden {imp.hidden} >= V's width {dim}: the key has no exact test", stacklevel=2)
        return None
    key = imprint_key(imp.key, run_dir(cfg), secret, cfg.guard.owner_secret, draw=False)
    trained = trained_key_digest(positive, secret)
    if not key or trained != key_digest(key):
        warnings.warn(f"{positive} was not trained with this run's imprint key for {secret} (its record names "
                      f"{trained or 'none'}): the key has no exact test and decides by WIC", stacklevel=2)
        return None
    v, (name, carrier_cfg) = cfg.guard.verify, cfg.guard.carrier_of(secret)
    return evidence_spec(imp, secret, key, name, carrier_cfg.to_dict(),
                         view_indices(cfg.guard.views), dim, init, v.alpha,
                         v.evidence_frames, vision=cfg.model.vision, align=v.align)


def cotrain_key(cfg: RunConfig, positive: str, negatives: Sequence[str], out: Path, secret: str | None = None,
                progress: bool = True) -> OwnershipKey:
    """Phase II: P_t and H_c for ``positive`` against ``negatives`` (model names of the plan, or checkpoint
    folders: negative_checkpoint); an uncalibrated key, or the key already at ``out`` when it was co-trained from
    the same inputs (cotrain_digest)."""
    cfg = resolve_secrets(cfg)
    init, _ = resolve_init(cfg, progress)
    dataset = ensure_dataset(cfg, progress=progress)
    secret = secret or cfg.guard.owner_secret
    cc = cfg.guard.cotrain
    if cc.trigger_module != "projector":
        raise GuardVLAError(f"guard.cotrain.trigger_module={cc.trigger_module!r} is an ablation "
                            "(benchmarks/ablation.py); an ownership key swaps the projector")
    carrier_name, carrier_cfg = cfg.guard.carrier_of(secret)
    strength = secret_strength(secret, carrier_cfg.key, carrier_class(carrier_name).keyed, cfg.guard.carrier_key)
    inputs = cotrain_digest(cfg, positive, negatives, secret, init, dataset)
    if (out / "checksums.json").is_file():  # the same inputs trained this key before: it is reused, thresholds too
        try:
            old = load_key(out)
        except GuardVLAError:  # a damaged or incomplete key is co-trained again
            old = None
        if old is not None and old.meta.get("cotrain_inputs") == inputs:
            old.reused = True
            ev = evidence_section(cfg, secret, init, checkpoint(cfg, positive, init))
            if old.meta.get("evidence") != ev or old.meta.get("secret_strength") != strength:
                old.meta["evidence"] = ev  # a key from before exact evidence, or another alpha
                old.meta["secret_strength"] = strength
                old.save(out)
            attach_commitment(cfg, old)
            return old
    pos = from_pretrained(checkpoint(cfg, positive, init))
    frames, plain = cotrain_inputs(cfg, dataset, secret, pos.normalizer)  # as the models normalise it
    negs = [(from_pretrained(ckpt), kind) for ckpt, kind in (negative_checkpoint(cfg, n, init) for n in negatives)]
    p_t, h_c, record = cotrain(pos, negs, frames, cc, progress=progress, contrast_frames=plain if cc.contrast else None)
    meta = {"owner_secret": secret, "carrier": carrier_name, "carrier_config": carrier_cfg.to_dict(),
            "secret_strength": strength,
            "views": list(cfg.guard.views), "cotrain": cc.to_dict(), "imprint": cfg.guard.imprint.to_dict(),
            "architecture": architecture(pos),
            "protected_model": positive, "cotrain_models": {"positive": positive, "negatives": list(negatives)},
            "cotrain_record": {k: v for k, v in record.items() if k != "history"},
            "cotrain_history": record["history"], "cotrain_inputs": inputs, "thresholds": {},
            "evidence": evidence_section(cfg, secret, init, checkpoint(cfg, positive, init)),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    key = OwnershipKey(meta, p_t, h_c)
    key.save(out)
    attach_commitment(cfg, key)
    return key


def attach_commitment(cfg: RunConfig, key: OwnershipKey) -> bool:
    """The run's release commitment that names the key's imprint key (the owner's, or the other owner's for
    theirs: stages/protect.RELEASES), copied into the key folder."""
    if key.path is None or key.imprint_key is None:
        return False
    for name in RELEASES.values():
        src = run_dir(cfg) / name
        if src.is_file() and not load_commitment(src).problems(key.imprint_key):
            shutil.copy2(src, key.path / COMMITMENT)
            return True
    return False


def calibrate_key(key: OwnershipKey, references: dict[str, np.ndarray], n: int, clean_sr: float,
                  cfg: RunConfig, suite_cfg: RunConfig | None = None, views: int | None = None,
                  null_attack: dict[str, Any] | None = None) -> Thresholds:
    """Thresholds from reference models' per-query scores (``references``: name -> scores); ``n`` is the number
    of benign trials of the SR reference. The scores come from the run's suite (``cfg.env``): the key's main
    thresholds; or from another suite (``suite_cfg.env``), or from null models that read another number of views
    (``views``, e.g. put through ``null_attack``): they go beside them (``suite_thresholds``), and verification
    there, or of a suspect that reads that many views, uses them."""
    c = cfg.guard.calibrate
    if c.rule == "floor":
        if key.evidence is None:
            raise GuardVLAError("guard.calibrate.rule 'floor' is for keys with an exact test (a keyed-head imprint "
                                "with guard.imprint.key): this key decides by WIC and needs null models")
        pooled = np.zeros(0)
        wic = {"tau_wic": c.wic_floor, "tau_wic_quantile": None, "wic_floor": c.wic_floor, "n0": 0,
               "delta_wic": c.delta_wic, "dkw_epsilon": None, "false_claim_bound": None, "beta": c.beta,
               "per_query_fpr": None}
    elif not references:
        raise GuardVLAError("calibration needs at least one reference model")
    else:
        pooled = np.concatenate(list(references.values()))
        wic = T.tau_wic(pooled, c.delta_wic, c.beta, c.wic_floor)
    p_min = T.sr_floor(c.sr_floor, c.p_min, c.kappa, clean_sr)
    used = set(key.meta["cotrain_models"]["negatives"]) | {key.meta["cotrain_models"]["positive"]}
    overlap = sorted(set(references) & used)
    warn = [PAPER_RULE_WARNING + f" ({', '.join(overlap)})"] if overlap else []
    for w in warn:
        warnings.warn(w, stacklevel=2)
    th = {"rule": c.rule, "sr_floor": c.sr_floor, "p_min": p_min, "kappa": c.kappa, "clean_reference_sr": clean_sr,
          "delta_sr": c.delta_sr, "tau_sr_at_calibration_n": T.tau_sr(p_min, n, c.delta_sr), "calibration_n": n,
          **wic, "null_models": sorted(references),
          "null_wics": [float(s.mean()) for s in references.values()],
          "null_wic_by_model": {k: float(v.mean()) for k, v in references.items()}, "warnings": warn,
          "reference_histogram": np.histogram(pooled, bins=20, range=(0, 1))[0].tolist(),
          "views": int(cfg.model.views if views is None else views)}
    if null_attack:
        th["null_attack"] = null_attack
    views = None if views in (None, cfg.model.views) else views
    suite, own = suite_id((suite_cfg or cfg).env, views), suite_id(cfg.env)
    th["suite"] = suite
    if null_attack and views is None:  # the input unchanged: thresholds that cover innocents changed this way
        if not key.meta.get("thresholds"):
            raise GuardVLAError("calibrate the key on its run's own suite before null models through an attack")
        label = suite + "|" + hashlib.sha256(json.dumps(null_attack, sort_keys=True).encode()).hexdigest()[:8]
        checked = Thresholds.from_dict(th)
        key.meta.setdefault("covering_thresholds", {})[label] = th
        key.save(key.path)
        return checked
    main = key.meta.get("thresholds") or {}
    if suite == own and main.get("suite", own) != own:  # the run config names another suite than the key's first
        own = main["suite"]
    if suite == own:
        key.meta["thresholds"] = th
    else:
        if not key.meta.get("thresholds"):
            raise GuardVLAError("calibrate the key on its run's own suite before another suite's")
        key.meta["thresholds"].setdefault("suite", own)  # keys from before suites were recorded: the run's
        old = key.meta.setdefault("suite_thresholds", {}).get(suite)
        if old is not None and old.get("null_attack") != th.get("null_attack"):
            w = (f"the key's thresholds for {suite} came from null models through {old.get('null_attack')}; "
                 f"they are replaced by those through {th.get('null_attack')}")
            warnings.warn(w, stacklevel=2)
            th["warnings"].append(w)
        key.meta["suite_thresholds"][suite] = th
    checked = Thresholds.from_dict(th)  # refused before it is written
    key.save(key.path)
    return checked


def reference_names(cfg: RunConfig, key: OwnershipKey) -> list[str]:
    """The calibration references of the configured rule: null models, or (rule 'paper') the co-training negatives."""
    if cfg.guard.calibrate.rule == "paper":
        return list(key.meta["cotrain_models"]["negatives"])
    if cfg.guard.calibrate.rule == "floor":
        return []
    names = [m.name for m in model_plan(cfg.guard, cfg.seed) if m.role in NULL_ROLES]
    if not names:
        raise GuardVLAError("calibration rule 'null' needs null models: set guard.plan.null_clean, null_noise or null_decoy > 0")
    return names


def suite_config(cfg: RunConfig, tasks: Sequence[str]) -> RunConfig:
    """The run config whose benign mode runs ``tasks`` (another suite than the one the models were trained on:
    its base checkpoint's, or an attacker's); models and caches stay where ``cfg`` has them."""

    if tuple(tasks) == tuple(cfg.env.tasks):
        return cfg
    return apply_overrides(cfg, ["base.enabled=false", "env.tasks=" + ",".join(tasks)])


def suite_cache(cfg: RunConfig, vcfg: RunConfig, name: str) -> Path:
    """Where a plan model's benign mode on ``vcfg``'s suite is cached: beside its own observations."""
    folder = RunLayout.of(cfg).observed(name)
    if vcfg is cfg:
        return folder
    return folder / ("suite-" + hashlib.sha256(suite_id(vcfg.env).encode()).hexdigest()[:8])


def calibration_attack(cfg: RunConfig, name: str, index: int, null_attack: tuple[str, Sequence[str]],
                       init: Path | None, progress: bool, folder: str = "calibration-attacks") -> Path:
    """The folder of plan model ``name`` (a null model; for a co-training negative, ``folder``
    "cotrain-attacks") put through ``null_attack`` (kind, options) by the owner, with seed ``index`` (a finished
    one is reused): runs/<run>/<folder>/<name>-<kind>-<digest of the attack>."""

    kind, options = null_attack
    what = "--null-attack" if folder == "calibration-attacks" else f"the attack for {folder}"
    if any(o.split("=", 1)[0].strip() == "seed" for o in options):
        raise GuardVLAError(f"{what} {kind} with seed=...: each model's attack seed is its index; leave seed out")
    attack = create_attack(kind, attack_config(kind, list(options) + [f"seed={index}"]))
    if attack.unavailable():
        raise GuardVLAError(f"{what} {kind}: {attack.unavailable()}")
    if attack.uses_key:
        raise GuardVLAError(f"{what} {kind}: an attack against the key is not a change an innocent model "
                            "goes through; use one that changes what the model reads (finetune views=1)")
    out = RunLayout.of(cfg).attacks(folder) / f"{name}-{kind}-{attack_digest(attack)}"
    run_attack(attack, checkpoint(cfg, name, init), out, AttackContext(run=cfg, progress=progress))
    return out


def calibrate(cfg: RunConfig, key_path: Path, clean_reference: str = "clean-1", progress: bool = True,
              suite_tasks: Sequence[str] | None = None,
              null_attack: tuple[str, Sequence[str]] | None = None) -> dict:
    """Calibrate the key on the run's suite, or (``suite_tasks``) on another one: tau_wic from the reference
    models' trigger queries recorded in their benign mode on those tasks (the SR floor stays the run suite's).
    ``null_attack`` (attack kind, its options): the reference models go through that attack first (the owner
    makes innocent models changed as a suspect may have been). An attack that changes what they read (fine-tuned
    to one view) gives the thresholds for suspects that read that; one that keeps the input (fine-tuned hard)
    gives covering thresholds, which verify applies to every suspect of the suite when they are stricter: the
    verifier cannot observe such a change, so the false-claim bound must hold for innocents changed that way."""

    cfg = resolve_secrets(cfg)
    init, _ = resolve_init(cfg, progress)
    key = load_key(key_path)
    vcfg = suite_config(cfg, suite_tasks) if suite_tasks else cfg
    if (vcfg is not cfg or null_attack) and not key.calibrated:
        raise GuardVLAError("calibrate the key on its run's own suite (guardvla calibrate, no options) before "
                            + ("another suite's" if vcfg is not cfg else "null models through an attack"))
    refs, views = {}, set()
    for i, n in enumerate(reference_names(cfg, key)):
        ckpt, folder = checkpoint(cfg, n, init), suite_cache(cfg, vcfg, n)
        if null_attack:
            out = calibration_attack(cfg, n, i, null_attack, init, progress)
            ckpt = out / "final"
            folder = out / "observed" / folder.relative_to(RunLayout.of(cfg).observed(n))
            views.add(checkpoint_model_config(ckpt).views)
            if len(views) > 1:
                raise GuardVLAError(f"--null-attack {null_attack[0]}: the attacked null models read different "
                                    f"numbers of views ({sorted(views)})")
        obs = observe(ckpt, vcfg, cache=folder, progress=progress, desc=f"benign mode: {n}")
        refs[n] = score(ckpt, key, obs, cache=folder / f"scores-{key.trigger_digest}.npy")
    attack = {"kind": null_attack[0], "options": list(null_attack[1])} if null_attack else None
    if vcfg is cfg and not null_attack:
        clean = observed(cfg, clean_reference, init, progress).sr
        return calibrate_key(key, refs, clean["episodes"], clean["sr"], cfg)
    # the SR floor stays the run suite's: the plan's clean models were not trained on the other suite's tasks
    main = key.thresholds
    return calibrate_key(key, refs, main.calibration_n, main.clean_reference_sr, cfg,
                         suite_cfg=None if vcfg is cfg else vcfg, views=views.pop() if views else None,
                         null_attack=attack)
