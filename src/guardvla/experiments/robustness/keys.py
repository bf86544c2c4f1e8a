"""The keys the robustness rows are verified under: variants of the owner's key, covering keys, and the
calibrations some rows need (the base suite, null models through the row's attack)."""

from __future__ import annotations

import dataclasses
import json

from guardvla.config import GuardVLAError, apply_overrides
from guardvla.experiments.robustness.rows import HIGH_LR, ROWS
from guardvla.guard.key import load_key
from guardvla.run.pipeline import resolve_init
from guardvla.stages.demo import cotrain_negatives
from guardvla.stages.method import calibrate, calibration_attack, cotrain_key, key_dir, suite_config


@dataclasses.dataclass(frozen=True)
class KeyVariant:
    """A key the owner co-trains another way, calibrated like the main key (and on the base suite)."""

    about: str
    overrides: tuple[str, ...] = ()
    """Run settings changed for its co-training."""
    hard_negatives: tuple[str, ...] = ()
    """Co-training negatives of the plan the owner puts through ``hard_attack`` (attack seed: their index), added
    to the usual negatives as non-anchor negatives (method.negative_checkpoint)."""
    hard_attack: tuple[str, tuple[str, ...]] | None = None


KEY_VARIANTS = {
    "base-frames": KeyVariant("co-trained on base-suite frames too (guard.cotrain.base_frames=1024)",
                              overrides=("guard.cotrain.base_frames=1024",)),
    "high-lr-negatives": KeyVariant("co-trained with noise-1 and decoy-1 fine-tuned at lr 1e-3 as extra negatives",
                                    hard_negatives=("noise-1", "decoy-1"), hard_attack=("finetune", HIGH_LR)),
}
"""``base-frames`` adds frames of the base suite's scenes to the co-training, so that the detector's scores on
other scenes are anchored for innocent models too; ``high-lr-negatives`` adds innocent models fine-tuned hard, so
that H_c learns to score such models low (clean-1, whose high-lr versions are the control rows, and the null
models stay unseen). Rows with ``key`` use one; ``--key-variant`` verifies every row under one."""


COVER = {"high-lr": ("finetune", list(HIGH_LR))}
"""Covering calibrations (label -> the owner's attack on the null models; it keeps their input): each gives a copy
of the main key, runs/<run>/key-cover-<label>, whose verify uses the strictest of the main tau_wic and the one
from the null models through that attack (guardvla calibrate --null-attack). Every row verified on the protected
suite with two views also records its decision under it: what covering innocents changed that way costs."""


def covering_key(cfg, key, label: str, progress: bool, key_label: str = "", cover: dict | None = None):
    """The COVER key ``label``: the main key (the same trigger modules, so cached scores are reused) with its
    covering thresholds from the null models through COVER[label] (attacked models cached); ``key_label``: the
    main key is that KEY_VARIANTS one."""
    import copy

    path = key_dir(cfg, (key_label + "-" if key_label else "") + "cover-" + label)
    main = load_key(key.path)
    main.meta = copy.deepcopy(main.meta)
    main.meta.pop("covering_thresholds", None)
    main.save(path)  # the main key's modules and thresholds as they are now
    calibrate(cfg, path, progress=progress, null_attack=(COVER if cover is None else cover)[label])
    return load_key(path)


def covers(row: str) -> bool:
    """Whether the COVER keys' covering thresholds apply to the row (two views, the protected suite, main key)."""
    spec = ROWS[row]
    return not (spec.base_suite or spec.null_attack or spec.key)


def verification_suite(cfg, row: str):
    """(the run config whose benign mode runs the row's verification suite, a name for its caches)."""
    if not ROWS[row].base_suite:
        return cfg, "observed"
    return suite_config(cfg, cfg.base.tasks), "observed-base-suite"


def calibrate_base_suite(cfg, key, progress: bool):
    """The key with thresholds for the base suite too, from the null models' benign mode and trigger queries
    there (both cached, so recalibrating on every call is cheap and follows the run's calibration settings)."""
    calibrate(cfg, key.path, progress=progress, suite_tasks=list(cfg.base.tasks))
    return load_key(key.path)


def variant_key(cfg, label: str, progress: bool):
    """The KEY_VARIANTS key ``label``: co-trained its way (cached by its inputs; hard negatives attacked once, in
    runs/<run>/cotrain-attacks/) and calibrated on the protected suite and the base suite; it lives in
    runs/<run>/key-<label>."""
    v = KEY_VARIANTS[label]
    kcfg, path = apply_overrides(cfg, list(v.overrides)), key_dir(cfg, label)
    negatives = cotrain_negatives(kcfg)
    if v.hard_negatives:
        init, _ = resolve_init(cfg, False)
        for i, name in enumerate(v.hard_negatives):
            out = calibration_attack(cfg, name, i, v.hard_attack, init, progress, folder="cotrain-attacks")
            negatives.append(str(out / "final"))
    cotrain_key(kcfg, "watermarked", negatives, path, progress=progress)
    calibrate(kcfg, path, progress=progress)
    return calibrate_base_suite(kcfg, load_key(path), progress)


def null_attack(row: str, extra: dict[str, list[str]]) -> tuple[str, list[str]]:
    """The owner's attack on the null models for a null_attack row, with the row's --option changes."""
    return ROWS[row].owner_attack(extra.get(row, []))


def calibrate_null_attacks(cfg, key, rows: list[str], extra: dict[str, list[str]], progress: bool):
    """The key with thresholds for every input the null_attack rows change to (the attacked null models and
    their benign mode cached, so recalibrating on every call is cheap). Rows whose attacks differ but change the
    input the same way share one entry of the key: the last one calibrated is what verify uses."""
    specs = {json.dumps(null_attack(r, extra)): null_attack(r, extra) for r in rows if ROWS[r].null_attack}
    if len(specs) > 1:
        raise GuardVLAError(f"the one-view rows' --option changes differ ({', '.join(specs)}): their null models would "
                         "share one entry of the key; run them with the same options")
    for kind, options in specs.values():
        calibrate(cfg, key.path, progress=progress, null_attack=(kind, options))
    return load_key(key.path)


def null_attack_thresholds(key, row: str, extra: dict[str, list[str]]) -> dict:
    kind, options = null_attack(row, extra)
    want = {"kind": kind, "options": options}
    th = next((t for t in key.meta.get("suite_thresholds", {}).values() if t.get("null_attack") == want), None)
    if th is None:
        raise GuardVLAError(f"the key {key.path} has no thresholds from null models through {want}")
    return th


def variant_record(label: str, key) -> dict:
    v = KEY_VARIANTS[label]
    return {"label": label, "about": v.about, "overrides": list(v.overrides), "hard_negatives": list(v.hard_negatives),
            "hard_attack": v.hard_attack, "key": str(key.path)}
