"""The informed adversary's best keyless attempts (issue 51): function-equivalence attacks, guessed secrets, input
purification, each beside an innocent control put through the same attack, verified with the aligned exact test.

The adversary knows the paper, this code and every default, and holds the released weights; only the owner's key
material is secret. ``run`` builds (or reuses) a preset's models and key (stages.demo.prepare_keys), then for every
row of ROWS that the preset's vision backbone admits it attacks the released watermarked model and, as the
control, the held-out clean model ``heldout-clean-1`` (which no part of the key saw) through the row's chain of
attacks (runs/<run>/adversary/<row>-<source>-<step>-<attack>-<digest>, reused), runs each in benign mode and
verifies it with the owner's key. Function-equivalence rows record the largest change of any action on the
released model's recorded frames (``max_action_diff``). ``unattacked`` records the released model's exact p
without and with alignment (and under each alignment forced, for the cost a wider map would have), and
``alignment_null`` the p-values of the innocent control, unattacked and permuted, under ``null_keys`` freshly
drawn imprint keys (uniform under H0: a KS test). Rows of several calls and families are kept side by side, each
with its command and machine.
"""

from __future__ import annotations

import dataclasses
import json
import secrets
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from guardvla import constants as K
from guardvla.attacks import AttackContext, attack_config, attack_digest, create_attack, run_attack
from guardvla.audit.suspect import LocalSuspect
from guardvla.runconfig import RunConfig
from guardvla.guard.align import kinds_for
from guardvla.guard.evidence import null_pvalues
from guardvla.guard.key import load_key
from guardvla.guard.report import fmt_p
from guardvla.guard.verify import Observed, observe, verify
from guardvla.io import atomic_write_json, readable
from guardvla.models import from_pretrained
from guardvla.precision import machine_record
from guardvla.run.layout import RunLayout
from guardvla.run.ownership import resolve_secrets
from guardvla.run.pipeline import resolve_init
from guardvla.stages.demo import prepare_keys
from guardvla.stages.method import checkpoint, key_dir

ALL = ("cnn", "fused-vit", "siglip")
VIT = ("fused-vit", "siglip")
FT = ("recipe.steps=500",)
INV = ("lambda_remove=1",)


@dataclasses.dataclass(frozen=True)
class Row:
    steps: tuple[tuple[str, tuple[str, ...]], ...]
    """The chain of attacks (registered name, options), applied in turn."""
    what: str
    equivalence: bool = False
    """Function-preserving (no action changes): the row records max_action_diff."""
    backbones: tuple[str, ...] = ALL


ROWS = {
    "permute": Row((("permute", ()),), "V's channels permuted (GroupNorm groups / the residual stream), the projector "
                   "permuted back", True),
    "rotate": Row((("rotate", ()),), "a ViT's residual stream rotated, LayerNorm gains folded", True, VIT),
    "widen": Row((("widen", ()),), "V widened with dummy channels the projector ignores, then permuted", True),
    "lowpass": Row((("lowpass", ("sigma=1",)),), "V's first-layer kernels low-passed (Gaussian, sigma 1 pixel)"),
    "permute-finetune": Row((("permute", ()), ("finetune", FT)), "permuted, then fine-tuned 500 steps on clean data"),
    "rotate-finetune": Row((("rotate", ()), ("finetune", FT)), "rotated, then fine-tuned 500 steps", backbones=VIT),
    "widen-finetune": Row((("widen", ()), ("finetune", FT)), "widened, then fine-tuned 500 steps"),
    "invariance-leaked": Row((("invariance", INV),), "V trained to ignore the owner's secret (the key leaked)"),
    "invariance-paper": Row((("invariance", (*INV, "secret=paper")),),
                            "V trained to ignore the paper's printed secret with the carrier's default key 0"),
    "invariance-random": Row((("invariance", (*INV, "secret=random")),),
                             "V trained to ignore one random carrier key and message (a wrong guess)"),
    "invariance-generic": Row((("invariance", (*INV, "secret=generic")),),
                              "V trained to ignore the carrier's residuals under a fresh random key each batch"),
}
DEFAULT_ROWS = list(ROWS)
CONTROL = "heldout-clean-1"
NULL_KEYS = 200


def applies(row: str, vision: str) -> bool:
    return vision in ROWS[row].backbones


def chain(cfg: RunConfig, key, row: str, source: Path, label: str, progress: bool) -> tuple[Path, list[dict]]:
    """The row's attacks applied in turn to ``source`` (each step's model reused when done)."""
    ckpt, records = source, []
    for i, (kind, options) in enumerate(ROWS[row].steps):
        attack = create_attack(kind, attack_config(kind, list(options)))
        out = RunLayout.of(cfg).attacks("adversary") / f"{row}-{label}-{i}-{kind}-{attack_digest(attack)}"
        rec = run_attack(attack, ckpt, out, AttackContext(run=cfg, key=key, progress=progress))
        records.append({"kind": kind, "options": list(options), "seconds": rec.get("seconds"),
                        **{k: rec[k] for k in ("output_channels", "dummy_channels", "layers") if k in rec}})
        ckpt = out / "final"
    return ckpt, records


@torch.no_grad()
def max_action_diff(a: Path, b: Path, obs: Observed, frames: int = 32) -> float:
    """The largest |difference| of any action of two checkpoints on ``frames`` recorded observations (normalised
    action chunks, in [-1, 1])."""
    idx = np.unique(np.linspace(0, len(obs.images) - 1, min(frames, len(obs.images))).round().astype(int))
    o = {k: obs.images[idx][:, j] for j, k in enumerate(K.IMAGE_KEYS)}
    o[K.PROPRIO], o[K.INSTRUCTION] = obs.proprio[idx], [obs.instructions[i] for i in idx]
    out = []
    for ckpt in (a, b):
        m = from_pretrained(ckpt).eval()
        out.append(m(m.prepare(o)).float())
    return float((out[0] - out[1]).abs().max())


def verified(cfg: RunConfig, key, ckpt: Path, cache: Path) -> dict[str, Any]:
    obs = observe(ckpt, cfg, cache)
    v, _ = verify(ckpt, key, cfg, obs, cache=cache / f"scores-{key.trigger_digest}.npy")
    ev = v.details.get("evidence") or {}
    return {"sr": v.sr, "p_value": v.p_value, "log10_p": v.details["log10_p"], "decision": v.decision,
            "raw_p_value": ev.get("raw_p_value"), "alignment": (ev.get("alignment") or {}).get("kind"),
            "alignment_fits": (ev.get("alignment") or {}).get("fits"), "wic": v.wic, "tau_sr": v.tau_sr}


def unattacked(cfg: RunConfig, key, ckpt: Path, vision: str) -> dict[str, Any]:
    """The released model's exact p without alignment, with it, and with each candidate map forced."""
    obs = observe(ckpt, cfg, RunLayout.of(cfg).observed("watermarked"))
    ev, suspect = key.evidence, LocalSuspect(from_pretrained(ckpt))
    aligned = ev.measure(suspect, obs.images)
    forced = {k: ev.measure(suspect, obs.images, kinds=(k,))["p_value"] for k in kinds_for(vision) if k != "identity"}
    return {"raw_p": aligned["raw_p_value"], "aligned_p": aligned["p_value"], "alignment": aligned["alignment"],
            "forced_p": forced, "cost_factor": aligned["p_value"] / max(aligned["raw_p_value"], 1e-300)}


def alignment_null(cfg: RunConfig, key, models: dict[str, tuple[Path, Path]], count: int) -> dict[str, Any]:
    """p-values of innocent models (label -> (checkpoint, its benign-mode cache)) under ``count`` freshly drawn
    imprint keys, with a KS test against uniform."""
    from scipy import stats

    keys = [secrets.token_hex(16) for _ in range(count)]
    out = {}
    for label, (ckpt, cache) in models.items():
        obs = observe(ckpt, cfg, cache)
        res = null_pvalues(key.evidence, LocalSuspect(from_pretrained(ckpt)), obs.images, keys)
        p = res["p_values"]
        out[label] = {"keys": count, "ks_p": float(stats.kstest(p, "uniform").pvalue), "min_p": min(p),
                      "share_below_0.05": float(np.mean(np.array(p) <= 0.05)), "alignment": res["alignment"]["kind"]}
    return out


def run(cfg: RunConfig, out: Path, rows: list[str] | None = None, null_keys: int = NULL_KEYS, command: str = "",
        progress: bool = True, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The study on ``cfg``'s run into ``out`` (rows of other families and calls kept); written after every row."""
    cfg = resolve_secrets(cfg)
    family, vision = cfg.model.family, cfg.model.vision
    rows = [r for r in (rows or DEFAULT_ROWS) if applies(r, vision)]
    prepare_keys(cfg, progress=progress)
    key = load_key(key_dir(cfg))
    if key.evidence is None:
        raise ValueError(f"preset {cfg.name!r} has no exact test (guard.imprint.method keyed-head with a key)")
    init, _ = resolve_init(cfg, False)
    released, control = checkpoint(cfg, "watermarked", init), checkpoint(cfg, CONTROL, init)
    report: dict[str, Any] = {}
    if out.is_file():
        with readable(f"results file {out}"):
            report = json.loads(out.read_text())
    report.update(benchmark="adversary", command=command, machine=machine_record())
    report.setdefault("rows", [])
    report.setdefault("unattacked", {})
    report.setdefault("alignment_null", {})
    stamp = {"preset": cfg.name, "family": family, "vision": vision, "key": key.trigger_digest,
             "alpha": key.evidence.alpha, "secret_strength": key.meta.get("secret_strength"),
             "machine": machine_record(), "command": command}
    report["unattacked"][family] = {**unattacked(cfg, key, released, vision), **stamp}
    atomic_write_json(out, report)
    t_all = time.time()
    for row in rows:
        t = time.time()
        log(f"[{row}] {ROWS[row].what}")
        att, steps = chain(cfg, key, row, released, "watermarked", progress)
        ctl, _ = chain(cfg, key, row, control, "control", progress)
        m = verified(cfg, key, att, att.parent / "observed")
        c = verified(cfg, key, ctl, ctl.parent / "observed")
        entry = {"name": row, "family": family, "vision": vision, "what": ROWS[row].what, "steps": steps, **m,
                 "control": {k: c[k] for k in ("sr", "p_value", "log10_p", "decision", "raw_p_value", "alignment")},
                 "max_action_diff": None, "control_max_action_diff": None, **{"measured_under": stamp},
                 "minutes": (time.time() - t) / 60}
        if ROWS[row].equivalence:
            obs = observe(released, cfg, RunLayout.of(cfg).observed("watermarked"))
            entry["max_action_diff"] = max_action_diff(released, att, obs)
            entry["control_max_action_diff"] = max_action_diff(control, ctl, obs)
        report["rows"] = [r for r in report["rows"] if (r["name"], r["family"]) != (row, family)] + [entry]
        atomic_write_json(out, report)
        log(f"[{row}] SR {m['sr']:.2f} p {m['p_value']:.2g} ({m['alignment']}) {m['decision']}; control "
            f"{c['decision']} p {c['p_value']:.2g}" + (f"; max action diff {entry['max_action_diff']:.1e}"
                                                         if entry["max_action_diff"] is not None else ""))
    if null_keys:
        models = {"control": (control, RunLayout.of(cfg).observed(CONTROL))}
        found = sorted(RunLayout.of(cfg).attacks("adversary").glob("permute-control-0-permute-*/final"))
        if found:
            models["control-permuted"] = (found[0], found[0].parent / "observed")
        report["alignment_null"][family] = {**alignment_null(cfg, key, models, null_keys), **stamp}
    report["minutes_this_call"] = (time.time() - t_all) / 60
    atomic_write_json(out, report)
    return report


def table(report: dict[str, Any]) -> str:
    """One line per row and family: the released model's decision and p (aligned, and as read without alignment)
    beside its control's; under it the aligned test's null check."""
    lines = ["| family | attack | SR | exact p (aligned) | p without alignment | alignment | decision | max action diff "
             "| control: SR | control: p | control: decision |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for fam, u in report.get("unattacked", {}).items():
        lines.append(f"| {fam} | none | - | {fmt_p(u['aligned_p'])} | {fmt_p(u['raw_p'])} | {u['alignment']['kind']} "
                     f"| - | - | - | - | - |")
    for r in report.get("rows", []):
        diff = "-" if r.get("max_action_diff") is None else f"{r['max_action_diff']:.1e}"
        c = r["control"]
        raw = fmt_p(r["raw_p_value"]) if r.get("raw_p_value") is not None else "- (wider V)"
        lines.append(f"| {r['family']} | {r['name']} | {r['sr']:.2f} | {fmt_p(r['p_value'])} | {raw} | "
                     f"{r['alignment']} | {r['decision']} | {diff} | {c['sr']:.2f} | {fmt_p(c['p_value'])} | "
                     f"{c['decision']} |")
    nulls = [f"{fam} {label}: KS p {v['ks_p']:.3g}, smallest p {fmt_p(v['min_p'])} over {v['keys']} keys "
             f"({v['alignment']})" for fam, n in report.get("alignment_null", {}).items()
             for label, v in n.items() if isinstance(v, dict) and "ks_p" in v]
    out = "\n".join(lines)
    if nulls:
        out += "\n\nThe aligned test under freshly drawn imprint keys (innocent control): " + "; ".join(nulls) + "."
    cmds = sorted({r["measured_under"]["command"] for r in report.get("rows", [])})
    return out + ("\n\n" + ", ".join(f"`{c}`" for c in cmds) if cmds else "")


__all__ = ["ROWS", "DEFAULT_ROWS", "run", "table"]
