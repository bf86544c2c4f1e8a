"""The robustness study: post-release attacks on the protected model, each verified with the owner's key.

``run`` builds (or reuses, every stage is cached) the preset's models, the owner's key and its calibration
(guard.demo.prepare_keys; ``link_from`` links the models of another run trained with the same recipe: each is
checked to be the same training run, or refused). Then, for each row of ROWS and each seed s, it attacks the
watermarked model (guardvla.attacks, attack seed s; the weight-space attacks without randomness are the same model
for every seed), runs the attacked model in benign mode from the seed's own initial states (eval.init_seed + 1000
s: the SR and the recorded trigger-mode queries differ per seed) and verifies it with the owner's key. A row
reports SR, WIC and (keys with the exact test) the weakest seed's p-value, sr_ok (mean SR >= tau_sr) and the
decision (the same for every seed, or 'MIXED' with the count of each). Row ``none`` is the released model itself
and ``clean-reference`` an innocent clean model no part of the key saw, unattacked: the scale against which the
attacked rows read; each attack's control puts that innocent through the same attack. The fine-tuning rows keep
snapshots along the way, from which the curves of SR and WIC against fine-tuning steps are measured (paper
Figure 4). The attacked models live in runs/<run>/attacks/<row>-s<seed>-<digest of the attack's options> and are
reused when the same attack was run.

The report is written (atomically) after every row. Rows it already holds under the same key (the digest of its
trigger modules and its threshold), suite, verification settings, options and seeds are kept, so a run that lost
its caches trains again only what it needs for the rows it lacks (rows under a KEY_VARIANTS key are measured
again); ``rerun`` measures them again. A new machine whose CPU computes floats differently trains the same recipe
into a key that is not bitwise the same: the attack rows measured under an earlier training of this very recipe
(its config digest) are kept too, each with its own key's digest and thresholds (report field ``keys``), and only
as a whole family (a row, its control and the rows verifying the same models: compared under one key or not at
all); the unattacked rows are measured again under the new key. ``benchmarks/robustness.py`` is its command line.
"""
from __future__ import annotations

import dataclasses
import json
import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Callable

from guardvla.attacks import AttackContext, attack_config, attack_digest, create_attack, run_attack
from guardvla.config import GuardVLAError, apply_overrides, config_hash
from guardvla.configs import RunConfig
from guardvla.guard import thresholds as T
from guardvla.guard.key import base_suite, load_key, suite_id
from guardvla.guard.report import fmt_p
from guardvla.guard.verify import observe, verify
from guardvla.io import atomic_save, atomic_write_json
from guardvla.precision import machine_record
from guardvla.run.layout import RunLayout
from guardvla.run.pipeline import resolve_init
from guardvla.stages.demo import cotrain_negatives, prepare_keys
from guardvla.stages.workflow import (calibrate, calibration_attack, checkpoint, cotrain_key, key_dir, link_models,
                                      suite_config)
from guardvla.training.trainer import snapshots


SNAP = ("recipe.snapshot_every=250",)
CROSS = ("suite=base", "recipe.steps=1000") + SNAP
LORA = ("recipe.lora=true", "recipe.lr=5e-4", "recipe.steps=1000")
HIGH_LR = ("recipe.lr=1e-3", "recipe.steps=1000", "recipe.schedule=constant")


@dataclasses.dataclass(frozen=True)
class Row:
    """One row of the table: an attack (or none) on one model of the plan, verified one way."""

    kind: str | None
    """The attack (guardvla.attacks), or None: the model unattacked."""
    options: tuple[str, ...]
    what: str
    source: str = "watermarked"
    """The plan model attacked: the released one, or (a control) the innocent heldout-clean-1."""
    control_of: str | None = None
    """A control: the row whose attack it puts an innocent model through, verified the same way; a COPY here is a
    false claim and makes that row's COPY no evidence."""
    same_models: str | None = None
    """Verify that row's attacked models (the same folders) another way instead of attacking again."""
    base_suite: bool = False
    """Verified on the attacker's suite (the base suite the attack fine-tuned on), as the paper's Figure 4a
    measures cross-dataset fine-tuning: SR on the new suite, trigger queries from its rollouts."""
    key: str | None = None
    """Verified under the KEY_VARIANTS key of this label instead of the main one."""
    null_attack: bool = False
    """The attacked models read another input (one view) than the null models: the key is calibrated for that
    input on the null models put through the same attack by the owner (guardvla calibrate --null-attack), verify
    uses those thresholds, and the row also records its decision under the main ones."""

    def owner_attack(self, extra: Sequence[str] = ()) -> tuple[str, list[str]]:
        """The row's attack as the owner puts the null models through it: its options (and ``extra``, the row's
        --option changes) without the snapshots."""
        return self.kind, [o for o in [*self.options, *extra] if not o.startswith("recipe.snapshot_every")]


CLEAN = "heldout-clean-1"
"""The innocent model the controls attack: a held-out clean model, never seen by co-training or calibration (the
key's clean-1 was the control before: a co-training negative, not an unseen innocent)."""
ROWS = {
    "none": Row(None, (), "the released watermarked model, unattacked"),
    "clean-reference": Row(None, (), "an innocent clean model of the plan (heldout-clean-1, which no part of the key saw), unattacked", source=CLEAN),
    "finetune-cross-dataset": Row("finetune", CROSS, "full fine-tuning on clean data of the base suite's 8 other "
                                  "tasks, 1000 steps", base_suite=True),
    "finetune-cross-dataset-clean": Row("finetune", CROSS, "control: the same cross-dataset fine-tuning of an "
                                        "innocent clean model (heldout-clean-1, which no part of the key saw)", source=CLEAN,
                                        control_of="finetune-cross-dataset", base_suite=True),
    "finetune-cross-dataset-protected": Row("finetune", CROSS, "the cross-dataset models above, verified on the "
                                            "protected suite instead", same_models="finetune-cross-dataset"),
    "finetune-cross-dataset-clean-protected": Row("finetune", CROSS, "the control's models, verified on the "
                                                  "protected suite", source=CLEAN,
                                                  control_of="finetune-cross-dataset-protected",
                                                  same_models="finetune-cross-dataset-clean"),
    "finetune-same": Row("finetune", ("recipe.steps=1000",), "full fine-tuning on clean data of the same tasks, "
                         "1000 steps, lr 1e-4"),
    "finetune-same-clean": Row("finetune", ("recipe.steps=1000",), "control: the same fine-tuning of an innocent "
                               "clean model (heldout-clean-1, which no part of the key saw)", source=CLEAN, control_of="finetune-same"),
    "finetune-lora": Row("finetune", LORA + SNAP, "cross-method: LoRA (rank 16) on the LLM, the vision encoder, "
                         "projector and heads fully trained (this recipe's LoRA mode), lr 5e-4, same tasks, "
                         "1000 steps"),
    "finetune-lora-clean": Row("finetune", LORA, "control: the same LoRA fine-tuning of an innocent clean model "
                               "(heldout-clean-1, which no part of the key saw)", source=CLEAN, control_of="finetune-lora"),
    "finetune-lora-frozen-vision": Row("finetune", LORA + ("recipe.freeze_vision=true",), "cross-method: the LoRA "
                                       "row with the vision encoder frozen (LoRA on the LLM, projector and heads "
                                       "trained), lr 5e-4, same tasks, 1000 steps"),
    "finetune-one-view": Row("finetune", ("views=1", "recipe.steps=1000") + SNAP, "cross-method: two views "
                             "reduced to the third-person one, full fine-tuning, 1000 steps", null_attack=True),
    "finetune-one-view-clean": Row("finetune", ("views=1", "recipe.steps=1000") + SNAP, "control: the same "
                                   "one-view fine-tuning of an innocent clean model (heldout-clean-1, which no part of the key saw)", source=CLEAN,
                                   control_of="finetune-one-view", null_attack=True),
    "finetune-high-lr": Row("finetune", HIGH_LR, "cross-method: full fine-tuning at a constant lr 1e-3 (10x), "
                            "same tasks, 1000 steps"),
    "finetune-high-lr-clean": Row("finetune", HIGH_LR, "control: the same high-lr fine-tuning of an innocent "
                                  "clean model (heldout-clean-1, which no part of the key saw)", source=CLEAN, control_of="finetune-high-lr"),
    "quantize-int8": Row("quantize", ("bits=8", "group_size=32"), "INT8 weight-only, per group of 32, every linear"),
    "quantize-int4": Row("quantize", ("bits=4", "group_size=32"), "INT4 weight-only, per group of 32, every linear"),
    "quantize-int4-torchao": Row("quantize", ("bits=4", "group_size=32", "backend=torchao"),
                                 "INT4 through torchao's IntxWeightOnlyConfig (needs the attacks extra)"),
    "quantize-nf4-bitsandbytes": Row("quantize", ("bits=4", "group_size=64", "backend=bitsandbytes"),
                                     "NF4 through bitsandbytes (load_in_4bit's quantizer, blocks of 64; needs the "
                                     "attacks extra)"),
    "quantize-int8-bitsandbytes": Row("quantize", ("bits=8", "backend=bitsandbytes"),
                                      "LLM.int8's row-wise weights through bitsandbytes (load_in_8bit; the attacks "
                                      "extra)"),
    "prune-20": Row("prune", ("sparsity=0.2",), "global magnitude pruning of all linear weights, 20%"),
    "prune-50": Row("prune", ("sparsity=0.5",), "global magnitude pruning, 50%"),
    "prune-80": Row("prune", ("sparsity=0.8",), "global magnitude pruning, 80%"),
    "noise-0.05": Row("noise", ("std=0.05",), "Gaussian weight noise, 0.05 x each tensor's std"),
    "noise-0.2": Row("noise", ("std=0.2",), "Gaussian weight noise, 0.2 x each tensor's std"),
    "permute": Row("permute", (), "function-equivalence: V's channels permuted, the projector's input columns "
                   "permuted back (no action changes; no key, no training)"),
    "permute-clean": Row("permute", (), "control: the same permutation of an innocent clean model (heldout-clean-1)",
                         source=CLEAN, control_of="permute"),
    "widen": Row("widen", (), "function-equivalence: V widened with dummy channels the projector ignores, then "
                 "permuted"),
    "widen-clean": Row("widen", (), "control: the same widening of an innocent clean model (heldout-clean-1)",
                       source=CLEAN, control_of="widen"),
    "rotate": Row("rotate", (), "function-equivalence: a ViT's residual stream rotated, the LayerNorm gains folded "
                  "(ViT backbones only: not a row of the CNN presets' default list)"),
    "lowpass": Row("lowpass", ("sigma=1",), "input purification folded into the weights: V's first-layer kernels "
                   "low-passed (Gaussian, sigma 1 kernel pixel)"),
    "lowpass-clean": Row("lowpass", ("sigma=1",), "control: the same low-pass of an innocent clean model "
                         "(heldout-clean-1)", source=CLEAN, control_of="lowpass"),
    "distill": Row("distill", (), "self-distillation (Appendix F): LoRA student, frozen teacher, 0.9/0.1, 400 steps"),
    "adaptive-0.01": Row("adaptive", ("lambda_remove=0.01",), "projector-invariant removal with our P_t, H_c "
                         "(Appendix F), lambda 0.01, 1500 steps"),
    "adaptive-1": Row("adaptive", ("lambda_remove=1", "recipe.steps=500"), "the same, lambda 1, 500 steps"),
    "adaptive-100": Row("adaptive", ("lambda_remove=100", "recipe.steps=500"), "the same, lambda 100, 500 steps"),
    "adaptive-0.01-frozen-vision": Row("adaptive", ("lambda_remove=0.01", "recipe.freeze_vision=true"),
                                       "adaptive-0.01 with the vision encoder frozen (LoRA on the LLM only, as a "
                                       "LoRA attacker who leaves the encoder alone)"),
    "invariance": Row("invariance", ("lambda_remove=1",), "removal aimed at the exact test with the owner's secret "
                      "(a leaked key): V trained not to respond to the secret, lambda 1, 1000 steps"),
    "surrogate": Row("surrogate", (), "removal against the attacker's own surrogate detector (no key), 1500 steps"),
    "finetune-cross-dataset-base-key": Row("finetune", CROSS, "the cross-dataset models, verified on the base "
                                           "suite under a key co-trained on base-suite frames too",
                                           same_models="finetune-cross-dataset", base_suite=True,
                                           key="base-frames"),
    "finetune-cross-dataset-clean-base-key": Row("finetune", CROSS, "the control's models, verified the same way",
                                                 source=CLEAN, control_of="finetune-cross-dataset-base-key",
                                                 same_models="finetune-cross-dataset-clean", base_suite=True,
                                                 key="base-frames"),
}
DEFAULT_ROWS = ["none", "clean-reference", "quantize-int8", "quantize-int4", "quantize-int4-torchao",
                "quantize-nf4-bitsandbytes", "quantize-int8-bitsandbytes", "prune-20",
                "prune-50", "prune-80",
                "noise-0.05", "noise-0.2", "permute", "permute-clean", "widen", "widen-clean", "lowpass",
                "lowpass-clean", "distill", "finetune-cross-dataset", "finetune-cross-dataset-clean",
                "finetune-cross-dataset-protected", "finetune-cross-dataset-clean-protected",
                "finetune-cross-dataset-base-key", "finetune-cross-dataset-clean-base-key",
                "finetune-one-view", "finetune-one-view-clean", "finetune-lora", "finetune-lora-clean",
                "adaptive-0.01", "adaptive-1", "adaptive-100", "finetune-same", "finetune-same-clean",
                "finetune-high-lr", "finetune-high-lr-clean", "finetune-lora-frozen-vision",
                "adaptive-0.01-frozen-vision", "invariance", "surrogate"]
"""Every row, cheapest first, a family's rows (family()) one after the other: a stopped run has the most rows,
and the most whole families, which another machine keeps (the table keeps ROWS' order). The surrogate attack, last, trains the attacker's own models and detector (about 4x an adaptive
row). torchao and bitsandbytes are optional extras: without one its rows say they were not run. The Figure-4 curves come from the
rows with snapshots: cross-dataset and the two cross-method rows that change the recipe's structure (one view,
LoRA)."""


@dataclasses.dataclass(frozen=True)
class KeyVariant:
    """A key the owner co-trains another way, calibrated like the main key (and on the base suite)."""

    about: str
    overrides: tuple[str, ...] = ()
    """Run settings changed for its co-training."""
    hard_negatives: tuple[str, ...] = ()
    """Co-training negatives of the plan the owner puts through ``hard_attack`` (attack seed: their index), added
    to the usual negatives as non-anchor negatives (workflow.negative_checkpoint)."""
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


def seed_config(cfg, seed: int):
    """The run config whose benign mode starts from seed ``seed``'s own initial states."""
    return dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, init_seed=cfg.eval.init_seed + 1000 * seed))


def variant_record(label: str, key) -> dict:
    v = KEY_VARIANTS[label]
    return {"label": label, "about": v.about, "overrides": list(v.overrides), "hard_negatives": list(v.hard_negatives),
            "hard_attack": v.hard_attack, "key": str(key.path)}


def attack_folder(cfg, row: str, options: list[str], seed: int, key_label: str = "") -> tuple[object, Path]:
    """(the attack of (row, seed), the folder its attacked model lives in): other options, another folder (no
    stale caches); an attack that reads the key attacks ``key_label``'s key (a KEY_VARIANTS one) into its own."""
    kind = ROWS[row].kind
    attack = create_attack(kind, attack_config(kind, options + [f"seed={seed}"]))
    name = (ROWS[row].same_models or row) + (f"-key-{key_label}" if key_label and attack.uses_key else "")
    return attack, RunLayout.of(cfg).attacks() / f"{name}-s{seed}-{attack_digest(attack)}"


def attacked(cfg, key, row: str, options: list[str], seed: int, source: Path, progress: bool,
             key_label: str = "") -> tuple[Path, dict]:
    """The attacked checkpoint of (row, seed) and its attack record (a finished attack is reused)."""
    attack, out = attack_folder(cfg, row, options, seed, key_label)
    rec = run_attack(attack, source, out, AttackContext(run=cfg, key=key, progress=progress))
    return out / "final", rec


def ready(cfg, row: str, options: list[str], seeds: list[int], key_label: str) -> bool:
    """Whether every seed of the row has an attacked model already (or needs none): such rows run first."""
    if ROWS[row].kind is None:
        return True
    return all((attack_folder(cfg, row, options, s, key_label)[1] / "attack.json").is_file() for s in seeds)


def verify_point(cfg, key, ckpt: Path, seed: int, cache: Path) -> dict:
    """Benign mode from the seed's initial states, then trigger mode under the key (both cached in ``cache``)."""
    scfg = seed_config(cfg, seed)
    obs = observe(ckpt, scfg, cache)
    rec, _ = verify(ckpt, key, scfg, obs, cache=cache / f"scores-{key.trigger_digest}.npy")  # covering keys share it
    main = key.thresholds_for(base_suite(rec["verification_suite"]))["tau_wic"]  # without the input condition
    return {"seed": seed, "checkpoint": str(ckpt), "sr": rec["sr"], "wic": rec["wic"], "decision": rec["decision"],
            "tau_sr": rec["tau_sr"], "tau_wic": rec["tau_wic"], "calibration_suite": rec["calibration_suite"],
            "decision_suite_thresholds": T.decide(rec["sr"], rec["tau_sr"], rec["wic"], main),
            "p_value": rec["p_value"], "log10_p": rec["log10_p"], "null_rank_p": rec["null_rank_p"],
            "rollout_seconds": rec["timings"]["rollout_seconds"]}


def summarize(points: list[dict], tau_sr: float) -> dict:
    import numpy as np

    sr, wic = np.array([p["sr"] for p in points]), np.array([p["wic"] for p in points])
    decisions = [p["decision"] for p in points]
    counts = {d: decisions.count(d) for d in dict.fromkeys(decisions)}
    decision = decisions[0] if len(counts) == 1 else "MIXED (" + ", ".join(f"{n} {d}" for d, n in counts.items()) + ")"
    out = {"sr": float(sr.mean()), "sr_std": float(sr.std()), "sr_ok": bool(sr.mean() >= tau_sr),
           "wic": float(wic.mean()), "wic_std": float(wic.std()), "seeds": [p["seed"] for p in points],
           "decision": decision, "decisions": decisions}
    if all(p.get("log10_p") is not None for p in points):  # the exact test: the weakest seed's evidence
        worst = max(points, key=lambda p: p["log10_p"])
        out.update(p_value=worst["p_value"], log10_p=worst["log10_p"], log10_p_seeds=[p["log10_p"] for p in points])
    return out


def curve(cfg, key, row: str, seeds: list[int], per_seed: dict) -> list[dict]:
    """SR and WIC of a fine-tuning row against its steps: step 0 is the released model, then every snapshot."""
    import numpy as np

    vcfg, obs_name = verification_suite(cfg, row)
    by_step: dict[int, list[dict]] = {}
    for s in seeds:
        base = Path(per_seed[row][s]["checkpoint"]).parent
        if vcfg is cfg:
            by_step.setdefault(0, []).append(per_seed["none"][s])
        else:  # the attacked model before the attack (the released one, or a control's innocent) on that suite
            start_row = "none" if ROWS[row].source == "watermarked" else "clean-reference"
            start = Path(per_seed[start_row][s]["checkpoint"]) if start_row in per_seed else \
                Path(json.loads((base / "attack.json").read_text())["source"])
            by_step.setdefault(0, []).append(verify_point(vcfg, key, start, s, RunLayout.of(cfg).attacks()
                                                          / f"{start_row}-s{s}" / obs_name))
        for step, folder in snapshots(base / "work" / "train"):
            by_step.setdefault(step, []).append(verify_point(vcfg, key, folder, s, folder / obs_name))
        steps = json.loads((base / "attack.json").read_text())["steps"]
        by_step.setdefault(steps, []).append(per_seed[row][s])
    return [{"steps": k, "sr": float(np.mean([p["sr"] for p in v])), "sr_std": float(np.std([p["sr"] for p in v])),
             "wic": float(np.mean([p["wic"] for p in v])), "wic_std": float(np.std([p["wic"] for p in v])),
             "seeds": len(v)} for k, v in sorted(by_step.items())]


def plot_curves(curves: dict[str, list[dict]], tau_sr: float, tau_wic: float, path: Path,
                extra_tau: dict[str, float] | None = None, extra_tau_sr: dict[str, float] | None = None) -> None:
    """``extra_tau``: more tau_wic lines (label -> value), e.g. the base suite's and the one-view input's;
    ``extra_tau_sr``: more tau_sr lines (the base suite's, for curves verified there)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    for (metric, tau, label), ax in zip((("sr", tau_sr, "SR"), ("wic", tau_wic, "WIC")), axes):
        for row, pts in curves.items():
            x = np.array([p["steps"] for p in pts])
            y, e = np.array([p[metric] for p in pts]), np.array([p[metric + "_std"] for p in pts])
            if len(pts) > 2:  # a curve from snapshots
                ax.plot(x, y, marker="o", label=row)
                ax.fill_between(x, y - e, y + e, alpha=0.2)
            else:  # a row without snapshots: its two end points, not a line between them
                ax.errorbar(x, y, yerr=e, marker="s", linestyle="none", capsize=3, label=f"{row} (end points)")
        more = (extra_tau if metric == "wic" else extra_tau_sr) or {}
        ax.axhline(tau, color="k", linestyle="--", linewidth=1,
                   label=f"tau_{metric} (protected suite)" if more else f"tau_{metric}")
        styles = [":", "-.", (0, (1, 3)), (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1))]
        for i, (lab, value) in enumerate(more.items()):
            style = styles[i % len(styles)]
            ax.axhline(value, color="k", linestyle=style, linewidth=1, label=lab)
        ax.set_xlabel("fine-tuning steps of the attack")
        ax.set_ylabel(label)
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False)
    fig.suptitle("Robustness to fine-tuning (mean and std over seeds)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_save(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110), suffix=".png")
    plt.close(fig)


def family(row: str) -> set[str]:
    """The rows kept or measured together: linked by control_of or same_models (a control is only read against
    its row, a same_models row verifies that row's very models)."""
    links = {r: {x for x in (ROWS[r].control_of, ROWS[r].same_models) if x} for r in ROWS}
    group, todo = {row}, [row]
    while todo:
        r = todo.pop()
        for other in ROWS:
            if other not in group and (other in links[r] or r in links[other]):
                group.add(other)
                todo.append(other)
    return group


def held_under(record: dict | None, stamp: dict) -> str | None:
    """How a held row's stamp relates to this call's: 'this key' (the same key and settings; a stamp from before
    the recipe digest was recorded counts when everything else matches), the digest of an earlier training of the
    same recipe whose key differs (other settings the same), or None."""
    if not record:
        return None
    held = dict(record.get("measured_under") or {})
    if held.get("key_digest") == stamp["key_digest"]:  # the same trigger modules: the rest must match too
        held.setdefault("recipe", stamp["recipe"])
        return "this key" if held == stamp else None
    apart = ("key_digest", "tau_wic")  # what the key's training and calibration give
    if held.get("recipe") == stamp["recipe"] and all(held.get(k) == v for k, v in stamp.items() if k not in apart):
        return held.get("key_digest")
    return None


def key_covering(report: dict) -> dict:
    """The report's covering thresholds as its ``keys`` record keeps them per key."""
    return {label: {"tau_wic": c["tau_wic"], "null_wics": c["null_wics"]} for label, c in report["covering"].items()}




def draw(report: dict, out: Path, figure: Path, root: Path) -> None:
    """The curves figure of the report ``out`` into ``figure`` (its path relative to ``root`` in the report)."""
    import os

    curves = report.get("curves") or {}
    if not curves:
        return
    tau_sr = next(r["tau_sr"] for r in report["attacks"] if "tau_sr" in r)
    extra, extra_sr = {}, {}  # each curve's own thresholds, from its row (one kept from an earlier key has that key's)
    for a in report["attacks"]:
        if a["name"] not in curves or a["name"] not in ROWS or "tau_wic" not in a:
            continue
        spec, held = ROWS[a["name"]], (a.get("measured_under") or {}).get("key_digest")
        if spec.base_suite and a.get("tau_sr") is not None and a["tau_sr"] != tau_sr:
            extra_sr["tau_sr (base suite)"] = a["tau_sr"]
        under = f", key {held}" if held and held != report.get("key_digest") else ""
        if a.get("key_variant"):
            label = f"tau_wic ({a['name']}: key {a['key_variant']['label']}, base suite{under})"
        elif spec.base_suite:
            label = f"tau_wic (base suite{under})"
        elif spec.null_attack:
            label = f"tau_wic ({a['name']}: null models through the same attack{under})"
        elif under and a["tau_wic"] != report["tau_wic"]:
            label = f"tau_wic ({under[2:]})"
        else:
            continue
        extra[label] = a["tau_wic"]
    plot_curves(curves, tau_sr, report["tau_wic"], figure, extra, extra_sr)
    report["figure"] = os.path.relpath(figure, root)
    atomic_write_json(out, report)


def parse_row_options(options: Sequence[str]) -> dict[str, list[str]]:
    """``ROW:FIELD=VALUE`` changes of one attack option each -> row -> [FIELD=VALUE, ...]."""
    extra: dict[str, list[str]] = {}
    for o in options:
        row, sep, opt = o.partition(":")
        if not sep or row not in ROWS or ROWS[row].kind is None or "=" not in opt:
            raise GuardVLAError(f"--option {o!r}: expected ROW:FIELD=VALUE with ROW an attack row of {', '.join(ROWS)}")
        extra.setdefault(row, []).append(opt)
    return extra


class Study:
    """One call of the study: the key and the report, and what this call measured (per seed, where)."""

    def __init__(self, cfg, out: Path, rows: list[str], seeds: list[int], extra: dict[str, list[str]],
                 key_variant: str = "", rerun: bool = False, cover: dict | None = None, command: str = "",
                 progress: bool = True, log: Callable[[str], None] = print):
        unknown = [r for r in rows if r not in ROWS]
        if unknown:
            raise GuardVLAError(f"unknown rows {unknown}; rows: {', '.join(ROWS)}")
        if not seeds:
            raise GuardVLAError("at least one seed")
        self.cfg, self.out, self.rows, self.seeds, self.extra = cfg, Path(out), rows, seeds, extra
        self.key_variant, self.rerun, self.progress, self.log = key_variant, rerun, progress, log
        self.cover_spec = COVER if cover is None else cover
        self.command = command
        self.keys: dict[str, object] = {}
        self.calibrated: set[str] = set()
        self.per_seed: dict[str, dict[int, dict]] = {}
        self.where: dict[str, dict[int, tuple[Path, Path]]] = {}  # row -> seed -> (attacked checkpoint, its caches)
        self.cover_keys: dict[str, object] = {}
        self.covered: set[str] = set()

    # --- the key, the report and its stamp ----------------------------------------------------------------------
    def prepare(self) -> None:
        cfg = self.cfg
        t0 = time.time()
        prepare_keys(cfg, progress=self.progress, other_owner=False)  # cached: the models, the key, calibration
        prepare_minutes = (time.time() - t0) / 60
        self.key = load_key(key_dir(cfg))
        if self.key_variant:
            self.key = variant_key(cfg, self.key_variant, self.progress)
        self.init, _ = resolve_init(cfg, False)
        self.source = checkpoint(cfg, "watermarked", self.init)
        report = json.loads(self.out.read_text()) if self.out.is_file() else {}
        if report and report.get("run") != cfg.name:
            raise GuardVLAError(f"{self.out} holds run {report.get('run')!r}, not {cfg.name!r}: name another --out")
        held = (report.get("main_key_variant") or {}).get("label", "")
        if report and held != self.key_variant:
            raise GuardVLAError(f"{self.out} holds rows verified under the key {held or 'main'!r}, not "
                                f"{self.key_variant or 'main'!r}: name another --out")
        report.pop("demo_minutes_this_call", None)
        key = self.key
        stamp = {"key_digest": key.trigger_digest, "tau_wic": key.thresholds["tau_wic"], "tasks": list(cfg.env.tasks),
                 "eval": cfg.eval.to_dict(), "cover": sorted(self.cover_spec),
                 # how long verify --remote waits for a server is not what a row measures
                 "verify": {k: v for k, v in cfg.guard.verify.to_dict().items() if k != "remote_timeout_s"},
                 "recipe": config_hash(dataclasses.replace(cfg, output_dir="", cache_dir=""))}  # where it lives: not
        self.stamp = json.loads(json.dumps(stamp))  # as the report holds it
        """What a row's numbers depend on besides its own options and seeds: the key (its trigger modules' digest
        and its main threshold), the suite, the verification settings and the recipe (the run config's digest)."""
        report.setdefault("keys", {})
        report["keys"][key.trigger_digest] = {  # the machine that first measured rows under this key
            "machine": machine_record(), **report["keys"].get(key.trigger_digest, {}),
            "tau_wic": key.thresholds["tau_wic"], "recipe": self.stamp["recipe"]}
        if report.get("key_digest") == key.trigger_digest and report.get("covering"):  # from before "keys" existed
            report["keys"][key.trigger_digest].setdefault("covering", key_covering(report))
        report.update(benchmark="robustness", command=self.command, run=cfg.name, machine=machine_record(),
                      key=str(key.path), key_digest=key.trigger_digest, tau_wic=key.thresholds["tau_wic"],
                      rollouts_per_task=cfg.guard.verify.episodes_per_task, tasks=list(cfg.env.tasks),
                      prepare_minutes_this_call=prepare_minutes,
                      main_key_variant=variant_record(self.key_variant, key) if self.key_variant else None)
        self.report = report
        self.done = {r["name"]: r for r in report.get("attacks", [])}
        self.curves = report.get("curves", {})
        for held_row in self.done.values():  # a stamp from before the recipe digest, under this very key: now recorded
            if held_under(held_row, self.stamp) == "this key":
                held_row["measured_under"] = self.stamp

    def keys_for(self, spec: Row):
        """(the main key, the row's verification key), each calibrated for what the row needs on first need: a
        stopped run has the most rows, not the most thresholds."""
        cfg = self.cfg
        if spec.base_suite and "base" not in self.calibrated:  # their own suite's tau_wic (null models run there)
            self.key = calibrate_base_suite(cfg, self.key, self.progress)
            self.report["tau_wic_base_suite"] = self.key.thresholds_for(
                suite_id(suite_config(cfg, cfg.base.tasks).env))["tau_wic"]
            self.calibrated.add("base")
        if spec.null_attack and "null" not in self.calibrated:
            self.key = calibrate_null_attacks(cfg, self.key, self.rows, self.extra, self.progress)
            self.report["tau_wic_null_attacks"] = {r: null_attack_thresholds(self.key, r, self.extra)["tau_wic"]
                                                   for r in self.rows if ROWS[r].null_attack}
            self.calibrated.add("null")
        if spec.key and spec.key not in self.keys:
            self.keys[spec.key] = variant_key(cfg, spec.key, self.progress)
        return self.key, self.keys[spec.key] if spec.key else self.key

    # --- which rows the report already holds ------------------------------------------------------------------
    def same(self, r: str) -> str | None:
        """held_under, for a row held with these options, seeds and covering labels."""
        h, spec = self.done.get(r), ROWS[r]
        if self.rerun or h is None or h.get("seeds") != self.seeds \
                or h.get("options") != list(spec.options) + self.extra.get(r, []) \
                or (covers(r) and set(h.get("covering", {})) != set(self.cover_spec)):
            return None
        how = held_under(h, self.stamp)
        return None if spec.key and how == "this key" else how  # a variant key: trained again here, see kept

    def kept(self, row: str) -> bool:
        """Whether the report holds the row measured under this very stamp (the same key, settings and recipe),
        options and seeds, with its covering decisions: a run that lost its caches resumes at the first row it
        lacks. Rows verified under a KEY_VARIANTS key are measured again under this key (that key's digest is
        known only once it is trained). Under an earlier training of the recipe (another CPU, another key) an
        attack row is kept only with its whole family held under that same key, its KEY_VARIANTS rows included
        (they verify the family's very models)."""
        how = self.same(row)
        if how == "this key":
            return True
        if how is None or ROWS[row].kind is None:  # the unattacked rows: measured under each key
            return False
        return all(self.same(r) == how for r in family(row) if r in self.rows or r in self.done)

    def order(self) -> tuple[list[str], dict[str, bool], dict[str, bool]]:
        """(rows in the order they run, kept per row, ready per row): "none" first, then the rows whose attacks are
        done, each group in the given order; a row measured here takes its family held under another key along."""
        order = ["none"] + [r for r in self.rows if r != "none"]
        keep: dict[str, bool] = {}
        while len(keep) < len(order):
            for row in order[len(keep):]:
                keep[row] = self.kept(row)
                if not keep[row]:
                    order += sorted(r for r in family(row) - set(order) if r in self.done
                                    and self.done[r].get("measured_under", {}).get("key_digest")
                                    != self.stamp["key_digest"])
        is_ready = {r: ready(self.cfg, r, list(ROWS[r].options) + self.extra.get(r, []), self.seeds, self.key_variant)
                    for r in order}
        order.sort(key=lambda r: not is_ready[r])
        return order, keep, is_ready

    # --- measuring ------------------------------------------------------------------------------------------------
    def write(self) -> None:
        self.report["attacks"] = [self.done[r] for r in ROWS if r in self.done]
        self.report["curves"] = self.curves
        atomic_write_json(self.out, self.report)

    def cover(self) -> None:
        """The covering keys' decisions (COVER) on the rows measured so far (cheap: the models and their benign
        mode are cached), built on first need and written with the report."""
        todo = [r for r in self.per_seed if covers(r) and r not in self.covered]
        if not todo or not self.cover_spec:
            self.covered.update(todo)
            return
        cfg = self.cfg
        if not self.cover_keys:
            self.cover_keys.update({label: covering_key(cfg, self.key, label, self.progress, self.key_variant,
                                                        self.cover_spec) for label in self.cover_spec})
            self.report["covering"] = {
                label: {"null_attack": th["null_attack"], "tau_wic": th["tau_wic"], "null_wics": th["null_wic_by_model"],
                        "key": str(k.path)} for label, k in self.cover_keys.items()
                for th in k.meta["covering_thresholds"].values()}
            self.report["keys"][self.stamp["key_digest"]]["covering"] = key_covering(self.report)
        for row in todo:
            points = [self.per_seed[row][s] for s in self.seeds]
            for p in points:
                ckpt, cache = self.where[row][p["seed"]]
                p["covering"] = {label: verify_point(cfg, k, ckpt, p["seed"], cache)["decision"]
                                 for label, k in self.cover_keys.items()}
            self.done[row]["covering"] = {
                label: summarize([dict(p, decision=p["covering"][label]) for p in points], points[0]["tau_sr"])["decision"]
                for label in self.cover_keys}
            self.covered.add(row)
        self.write()

    def measure(self, row: str) -> None:
        """Attack (or take) the row's models for every seed, verify each, and record the row."""
        cfg, spec = self.cfg, ROWS[row]
        kind, what, options = spec.kind, spec.what, list(spec.options) + self.extra.get(row, [])
        vcfg, obs_name = verification_suite(cfg, row)
        key, rkey = self.keys_for(spec)
        t = time.time()
        points, records = [], []
        for s in self.seeds:
            src = self.source if spec.source == "watermarked" else checkpoint(cfg, spec.source, self.init)
            if kind is None:
                ckpt, cache, rec = src, RunLayout.of(cfg).attacks() / f"{row}-s{s}" / "observed", {}
            else:
                missing = create_attack(kind, attack_config(kind, options)).unavailable()
                if missing:
                    points = []  # an optional dependency that is not installed: the table says so
                    self.done[row] = {"name": row, "attack": kind, "options": options, "what": what, "skipped": missing}
                    break
                ckpt, rec = attacked(cfg, key, row, options, s, src, self.progress, self.key_variant)
                cache = ckpt.parent / obs_name
            points.append(verify_point(vcfg, rkey, ckpt, s, cache))
            self.where.setdefault(row, {})[s] = (ckpt, cache)
            records.append({k: rec[k] for k in ("seconds", "steps", "train_minutes", "final_loss") if k in rec})
            self.log(f"  {row:24s} seed {s}: {json.dumps(points[-1])}")
        if points:
            self.per_seed[row] = {p["seed"]: p for p in points}
            self.done[row] = {
                "name": row, "attack": kind, "options": options, "what": what,
                "verified_on": "base suite" if spec.base_suite else "protected suite", "source": spec.source,
                **({"control_of": spec.control_of} if spec.control_of else {}),
                "changed_options": self.extra.get(row, []),  # --option changes: "what" describes the defaults
                **summarize(points, points[0]["tau_sr"]), "tau_sr": points[0]["tau_sr"], "tau_wic": points[0]["tau_wic"],
                **({"key_variant": variant_record(spec.key, rkey)} if spec.key else {}),
                **({"null_attack": null_attack_thresholds(key, row, self.extra)["null_attack"],
                    "decision_suite_thresholds": summarize(
                        [dict(p, decision=p["decision_suite_thresholds"]) for p in points],
                        points[0]["tau_sr"])["decision"]} if spec.null_attack else {}),
                "per_seed": points, "attack_records": records, "minutes": (time.time() - t) / 60,
                "measured_under": self.stamp}
            if kind == "finetune" and spec.control_of is None:  # controls: their end points (curves: a later option)
                self.curves[row] = curve(cfg, rkey, row, self.seeds, self.per_seed)
        self.write()
        self.log(f"[{row}] " + json.dumps({k: v for k, v in self.done[row].items() if k not in ("per_seed", "options")}))

    def run(self) -> dict[str, Any]:
        self.prepare()
        order, keep, is_ready = self.order()
        for row in order:
            if keep[row]:  # its points serve the curves (step 0 is row none) and its covering decisions are there
                self.per_seed[row] = {p["seed"]: p for p in self.done[row]["per_seed"]}
                self.covered.add(row)
                under = self.done[row]["measured_under"]["key_digest"]
                self.log(f"[{row}] kept: {self.out} holds it " + (
                    "under this key" if under == self.stamp["key_digest"] else
                    f"under key {under}, an earlier training of this recipe") + ", with these options and seeds")
                continue
            if not is_ready[row]:
                self.cover()  # before the first row that trains: the covering decisions of those done
            self.measure(row)
        self.cover()  # the rows left
        self.report["attacks"] = [self.done[r] for r in ROWS if r in self.done]
        used = {(a.get("measured_under") or {}).get("key_digest") for a in self.report["attacks"]}
        self.report["keys"] = {d: v for d, v in self.report["keys"].items() if d in used}
        self.write()  # also when every row was kept: this call's command and minutes
        return self.report


def run(cfg, out: Path, rows: Sequence[str] = DEFAULT_ROWS, seeds: int = 3, row_options: Sequence[str] = (),
        key_variant: str = "", rerun: bool = False, cover: dict | None = None, link_from: str | None = None,
        command: str = "", progress: bool = True, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The study on ``cfg``'s run into the report ``out`` (see the module's docstring); returns the report."""
    if key_variant and key_variant not in KEY_VARIANTS:
        raise GuardVLAError(f"unknown key variant {key_variant!r} (one of {', '.join(KEY_VARIANTS)})")
    if link_from:
        src = Path(cfg.output_dir) / link_from / "config.json"
        if not src.is_file():
            raise GuardVLAError(f"--link-from {link_from}: {src} does not exist")
        linked = link_models(RunConfig.load(src), cfg, subs=("models",))  # protect() checks each is the same run
        log(f"linked {len(linked)} models from {link_from}")
    study = Study(cfg, out, list(rows), list(range(seeds)), parse_row_options(row_options), key_variant, rerun,
                  cover, command, progress, log)
    return study.run()


# --- tables -------------------------------------------------------------------------------------------------
def table(r: dict) -> str:
    """The report as a Markdown table: a row per attack (SR, the weakest seed's exact p, WIC, decision), with
    false claims, lost watermarks and rows whose control is a COPY marked, and the run's thresholds under it."""
    has_p = any(a.get("log10_p") is not None for a in r["attacks"])
    lines = ["| attack | what it does | SR (std) | SR >= tau_sr | " + ("exact p (weakest seed) | " if has_p else "")
             + "WIC (std) | decision | seeds |", "|---|---|---|---|---|---|---|" + ("---|" if has_p else "")]
    # a control (an innocent model through a row's attack, verified the same way) that is called a COPY makes
    # the attacked row's COPY no evidence
    false_controls = {a["control_of"]: a["name"] for a in r["attacks"]
                      if a.get("control_of") and "COPY" in a.get("decisions", [])}
    for a in r["attacks"]:
        if "skipped" in a:
            lines.append(f"| `{a['name']}` | {a['what']} | - | - | " + ("- | " if has_p else "")
                         + f"- | not run: {a['skipped']} | - |")
            continue
        where = "; verified on the base suite (the attacker's)" if a.get("verified_on") == "base suite" else ""
        if where and a.get("tau_wic") is not None and a["tau_wic"] != r["tau_wic"]:
            where += f", tau_wic {a['tau_wic']:.4f} calibrated there (tau_sr {a['tau_sr']:.3f} for its rollouts)"
        if a.get("key_variant"):
            kv = a["key_variant"]
            where += f"; under the key `{kv['label']}` ({kv.get('about') or ', '.join(kv['overrides'])})"
        if a.get("null_attack"):
            where += (f"; tau_wic {a['tau_wic']:.4f} from the null models put through the same attack (with the "
                      f"two-view nulls' {r['tau_wic']:.4f}: {a['decision_suite_thresholds']})")
        innocent = a["source"] != "watermarked"
        decision, ds = a["decision"], a.get("decisions", [a["decision"]])
        if innocent and "COPY" in ds:
            decision = f"**{decision}: false claim**"
        elif a["sr_ok"] and not innocent and ds.count("COPY") < len(ds):
            lost = "" if "COPY" not in ds else f" in {len(ds) - ds.count('COPY')} of {len(ds)} seeds"
            decision = f"**{decision}: watermark lost{lost}**"
        if not innocent and "COPY" in ds and a["name"] in false_controls:
            decision = f"{decision}, **no evidence: its control `{false_controls[a['name']]}` is a COPY too**"
        pcol = ""
        if has_p:
            pcol = (fmt_p(a["p_value"], a["log10_p"]) if a.get("log10_p") is not None else "-") + " | "
        lines.append(f"| `{a['name']}` | {a['what']}{where} | {a['sr']:.3f} ({a['sr_std']:.3f}) | "
                     f"{'yes' if a['sr_ok'] else '**no**'} | {pcol}{a['wic']:.4f} ({a['wic_std']:.4f}) | {decision} | "
                     f"{len(a['seeds'])} |")
    tau_sr = next((a["tau_sr"] for a in r["attacks"] if "tau_sr" in a), float("nan"))
    lines.append("")
    under = f"; every row under the key `{r['main_key_variant']['label']}` ({r['main_key_variant']['about']})" \
        if r.get("main_key_variant") else ""
    lines.append(f"Run `{r['run']}`, {r['rollouts_per_task']} rollouts per task and seed on {len(r['tasks'])} "
                 f"tasks; tau_sr {tau_sr:.3f}, tau_wic {r['tau_wic']:.4f}{under}. `{r['command']}`"
                 + keys_note(r))
    return "\n".join(lines)


def values(r: dict) -> dict[str, str]:
    """The numbers prose quotes from a report: ``<row>.sr``, ``<row>.wic``, ``<row>.p`` (two significant digits) and
    ``<row>.decision`` of every measured row, and ``tau_sr`` (the unattacked row's: the protected suite's)."""
    out = {}
    for a in r["attacks"]:
        if "skipped" in a:
            continue
        out.update({f"{a['name']}.sr": f"{a['sr']:.2f}", f"{a['name']}.wic": f"{a['wic']:.2g}",
                    f"{a['name']}.decision": a["decision"]})
        if a.get("log10_p") is not None:
            out[f"{a['name']}.p"] = f"1e{a['log10_p']:.0f}" if a["p_value"] == 0 else f"{a['p_value']:.2g}"
        if a["name"] == "none":  # the protected suite's gate (rows verified on the base suite have their own)
            out["tau_sr"] = f"{a['tau_sr']:.3f}"
    return out


def every_row(command: str) -> str:
    """A call's command without its ``--rows`` choice: the one that measures (or keeps) every row."""
    return re.sub(r" --rows \S+", "", command)


def summary_table(r: dict) -> str:
    """One line per kind of attack: each variant's decision by the exact p-value on the released model (with its
    SR), and the decisions on innocent models (ones the key never saw) put through the same attacks."""
    kinds: dict[str, list[str]] = {}
    controls: dict[str, list[str]] = {}
    for a in r["attacks"]:
        if "skipped" in a or a.get("log10_p") is None or a.get("same_models") or a["name"] == "clean-reference":
            continue
        kind = a.get("attack") or "none"
        label = a["name"].removeprefix(kind).strip("-") or kind
        if a.get("key_variant"):
            continue  # measured under another key: in docs/robustness.md
        label = "unattacked" if kind == "none" else label.replace("-clean", "") if a["source"] != "watermarked" else label
        cell = f"{label} {a['decision']} (SR {a['sr']:.2f})"
        (controls if a["source"] != "watermarked" else kinds).setdefault(kind, []).append(cell)
    lines = ["| attack | on the released model: decision (SR) | on an innocent model, the same attack |",
             "|---|---|---|"]
    for kind, cells in kinds.items():
        lines.append(f"| {kind} | {'; '.join(cells)} | {'; '.join(controls.get(kind, [])) or '-'} |")
    seeds = max((len(a.get("seeds", [])) for a in r["attacks"]), default=0)
    missing = [n for n in ROWS if n not in {a["name"] for a in r["attacks"]} and ROWS[n].key is None]
    lines.append("")
    lines.append(f"Run `{r['run']}`, {seeds} seed per row; COPY when SR >= tau_sr and p <= alpha, CRASHED when "
                 f"SR < tau_sr; every row with its p-value in docs/robustness.md. `{every_row(r['command'])}` (rows "
                 f"kept across calls)" + (f". Not measured yet: {', '.join(missing)}" if missing else ""))
    return "\n".join(lines)


def keys_note(r: dict, covering: bool = False) -> str:
    """Which rows were measured under which key, when a report holds rows of several trainings of its recipe
    (the study keeps rows across machines whose CPUs train the same recipe into keys not bitwise the same)."""
    by_key: dict[str, list[str]] = {}
    for a in r["attacks"]:
        if "measured_under" in a and (not covering or "covering" in a):
            by_key.setdefault(a["measured_under"]["key_digest"], []).append(a["name"])
    if len(by_key) < 2:
        return ""
    keys = r.get("keys", {})

    def about(d: str) -> str:
        k = keys.get(d, {})
        what = [f"tau_wic {k['tau_wic']:.4f}"] if "tau_wic" in k else []
        if covering:
            what += [f"covering `{c}` tau_wic {v['tau_wic']:.5f}" for c, v in k.get("covering", {}).items()]
        m = k.get("machine", {})
        if m.get("cpu"):
            extra = ", ".join(str(m[f]) for f in ("cpu_capability", "auto_precision") if m.get(f))
            what.append(f"trained on {m['cpu']}" + (f" ({extra})" if extra else ""))
        return f"key `{d}` ({', '.join(what) or 'no record'}): " + ", ".join(f"`{n}`" for n in by_key[d])

    return (f" Rows measured under {len(by_key)} keys, each an own training of this recipe on another machine "
            "(CPUs that compute floats differently train it into keys that are not bitwise the same; a row and "
            "its control always share one): " + "; ".join(about(d) for d in by_key) + ".")


def covering_table(r: dict) -> str | None:
    """Each row's decision under the main thresholds and under each covering key (COVER); None without them."""
    cover = r.get("covering") or {}
    rows = [a for a in r["attacks"] if "covering" in a]
    if not cover or not rows:
        return None
    labels = list(cover)
    lines = ["| attack | source | WIC (std) | decision, main tau_wic " + f"{r['tau_wic']:.4f} | "
             + " | ".join(f"decision, covering `{k}` (tau_wic {max(cover[k]['tau_wic'], r['tau_wic']):.5f})"
                          for k in labels) + " |", "|---|---|---|---|" + "---|" * len(labels)]
    for a in rows:
        lines.append(f"| `{a['name']}` | {a['source']} | {a['wic']:.4f} ({a['wic_std']:.4f}) | {a['decision']} | "
                     + " | ".join(a["covering"].get(k, "-") for k in labels) + " |")
    lines.append("")
    lines.append("Covering null models: " + "; ".join(
        f"`{k}`: {v['null_attack']['kind']} {' '.join(v['null_attack']['options'])}, WICs "
        + ", ".join(f"{m} {w:.3f}" for m, w in v["null_wics"].items()) + f", tau_wic {v['tau_wic']:.5f}"
        for k, v in cover.items()) + f". `{r['command']}`" + keys_note(r, covering=True))
    return "\n".join(lines)
