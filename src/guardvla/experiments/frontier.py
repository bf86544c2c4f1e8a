"""The removal frontier: what an attacker must give up to remove the watermark.

For each attack family (SWEEPS) the study sweeps the attack's strength. At every point the released watermarked
model and an innocent control (``heldout-clean-1``, a model no part of the key or its calibration saw) go through
the same attack with the same seed, and both are verified with the owner's key: benign-mode SR from the seed's own
initial states, the exact p-value, the paper's WIC and the decision. The frontier of a family is the released
model's (SR, log10 p) along the sweep: the watermark is removed where p rises above alpha, and the SR there is what
removal costs; the control's points say whether the same attack makes an innocent model look like a copy.

Attacked models live in ``runs/<run>/attacks/frontier-<family>-<source>-s<seed>-<digest>``; a model that the
robustness study attacked with the same options and seed from the same source is reused. The report is written
atomically after every point; points already held under the same key and settings are kept, so an interrupted
call resumes. ``benchmarks/frontier.py`` is its command line.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from guardvla.attacks import AttackContext, attack_config, attack_digest, create_attack, run_attack
from guardvla.config import GuardVLAError, config_hash
from guardvla.experiments.robustness import CLEAN, verify_point
from guardvla.guard.key import load_key
from guardvla.guard.verdict import COPY
from guardvla.io import atomic_save, atomic_write_json
from guardvla.precision import machine_record
from guardvla.run.layout import RunLayout
from guardvla.run.pipeline import resolve_init
from guardvla.stages.demo import prepare_keys
from guardvla.stages.method import checkpoint, key_dir


@dataclasses.dataclass(frozen=True)
class Sweep:
    kind: str
    field: str
    """The attack option that sets the strength (``field=value`` is added to ``fixed``)."""
    strengths: tuple
    fixed: tuple[str, ...] = ()
    about: str = ""

    def options(self, strength) -> list[str]:
        return [*self.fixed, f"{self.field}={strength}"]


SWEEPS = {
    "finetune-lr": Sweep("finetune", "recipe.lr", (1e-4, 3e-4, 1e-3, 3e-3),
                         ("recipe.steps=1000", "recipe.schedule=constant"),
                         "full fine-tuning on clean data of the same tasks, 1000 steps at a constant learning rate"),
    "finetune-steps": Sweep("finetune", "recipe.steps", (250, 1000, 3000), ("recipe.lr=1e-3", "recipe.schedule=constant"),
                            "full fine-tuning at a constant lr 1e-3 (10x), for more and more steps"),
    "finetune-cross-lr": Sweep("finetune", "recipe.lr", (1e-4, 1e-3), ("suite=base", "recipe.steps=1000",
                                                                     "recipe.schedule=constant"),
                               "full fine-tuning on clean data of the base suite's other tasks (cross-dataset), "
                               "1000 steps at a constant learning rate"),
    "prune": Sweep("prune", "sparsity", (0.2, 0.5, 0.6, 0.7, 0.8), (), "global magnitude pruning of every linear"),
    "quantize": Sweep("quantize", "bits", (8, 4, 3, 2), ("group_size=32",), "weight-only INT-k, groups of 32"),
    "noise": Sweep("noise", "std", (0.05, 0.2, 0.5, 1.0), (), "Gaussian weight noise, x each tensor's std"),
    "adaptive": Sweep("adaptive", "lambda_remove", (0.01, 1.0, 100.0), ("recipe.steps=500",),
                      "removal with the owner's P_t and H_c (a leaked key), 500 steps"),
    "adaptive-steps": Sweep("adaptive", "recipe.steps", (250, 500, 1500), ("lambda_remove=1.0",),
                            "removal with the owner's P_t and H_c (a leaked key) at lambda 1, for more and more steps"),
    "surrogate": Sweep("surrogate", "lambda_remove", (0.01, 1.0), (),
                       "removal against the attacker's own surrogate detector (no key), 1500 steps"),
    "invariance": Sweep("invariance", "lambda_remove", (0.1, 1.0, 10.0), (),
                        "V trained not to respond to the owner's secret (a leaked key), 1000 steps"),
    "extraction": Sweep("distill", "student", ("base", "scratch"),
                        ("own_data=true", "distill_weight=1.0", "feature_weight=0.0", "recipe.lora=false",
                         "recipe.steps=1000", "recipe.lr=3e-4", "recipe.warmup_steps=50"),
                        "a student from the public base (or from scratch) trained on the released model's actions "
                        "on the attacker's own demonstrations of the tasks, 1000 steps, full fine-tuning"),
}
EXTRACTION = "extraction"
"""The family whose points the report also lists as ``extraction`` (student_init, sr, p_value, decision)."""
SOURCES = {"watermarked": "wm", CLEAN: "control"}


def with_keys(report: dict) -> dict:
    """A report from before points named their key (one ``stamp.key_digest`` for all): each point and the
    unattacked rows moved under that key, so that points measured under a later training of the preset keep
    theirs (one report, several keys, each with its machine)."""
    old = (report.get("stamp") or {}).pop("key_digest", None)
    if old is None:
        return report
    report.setdefault("keys", {})[old] = {"machine": report.get("machine"), "key": report.get("key"),
                                          "unattacked": report.get("unattacked", {})}
    for fam in report.get("families", {}).values():
        for p in fam["points"]:
            p.setdefault("key", old)
    for e in (*report.get("multi_key", []), *report.get("adaptive_one_key", [])):
        e.setdefault("key", old)
    return report


def attack_point(cfg, key, sweep: Sweep, family: str, strength, seed: int, source_name: str, init,
                 progress: bool) -> tuple[Path, dict]:
    """The attacked checkpoint of (family, strength, seed) from the plan model ``source_name`` and its record; a
    finished attack with the same options, seed and source anywhere under the run's attacks/ is reused."""
    attack = create_attack(sweep.kind, attack_config(sweep.kind, sweep.options(strength) + [f"seed={seed}"]))
    if attack.unavailable():
        raise GuardVLAError(f"{family} at {strength}: {attack.unavailable()}")
    source = checkpoint(cfg, source_name, init)
    folder = RunLayout.of(cfg).attacks()
    digest = attack_digest(attack)
    for old in sorted(folder.glob(f"*-s{seed}-{digest}")):
        rec = old / "attack.json"
        if rec.is_file() and (old / "final").is_dir() and \
                Path(json.loads(rec.read_text()).get("source", "")).resolve() == source.resolve():
            out = old
            break
    else:
        out = folder / f"frontier-{family}-{SOURCES[source_name]}-s{seed}-{digest}"
    record = run_attack(attack, source, out, AttackContext(run=cfg, key=key, progress=progress))
    return out / "final", record


def measure_point(cfg, key, sweep: Sweep, family: str, strength, seed: int, init, progress: bool) -> dict:
    """The released model and the control through the attack at ``strength``, each verified with the key."""
    point: dict[str, Any] = {"strength": strength, "seed": seed, "options": sweep.options(strength)}
    for source_name, prefix in (("watermarked", ""), (CLEAN, "control_")):
        t0 = time.time()
        ckpt, record = attack_point(cfg, key, sweep, family, strength, seed, source_name, init, progress)
        v = verify_point(cfg, key, ckpt, seed, ckpt.parent / "observed")
        point.update({f"{prefix}{k}": v[k] for k in ("sr", "p_value", "log10_p", "wic", "decision")})
        point[f"{prefix}checkpoint"] = str(ckpt)
        point[f"{prefix}minutes"] = (time.time() - t0) / 60
        point[f"{prefix}attack_seconds"] = record.get("seconds")
    return point


def run(cfg, out: Path, families: Sequence[str] = tuple(SWEEPS), seeds: int = 1, command: str = "",
        progress: bool = True, log: Callable[[str], None] = print,
        sweeps: dict[str, Sweep] | None = None) -> dict[str, Any]:
    """The frontier of each family on ``cfg``'s run into ``out`` (see the module's docstring); returns it.
    ``sweeps``: other families than SWEEPS (a test's short ones)."""
    sweeps = SWEEPS if sweeps is None else sweeps
    unknown = [f for f in families if f not in sweeps]
    if unknown:
        raise GuardVLAError(f"unknown families {unknown}; families: {', '.join(sweeps)}")
    if seeds < 1:
        raise GuardVLAError("at least one seed")
    out = Path(out)
    prepare_keys(cfg, progress=progress, other_owner=False)  # cached: the models, the key, its calibration
    key = load_key(key_dir(cfg))
    if key.evidence is None:
        raise GuardVLAError(f"the key {key.path} has no exact test: the frontier reads p-values (a causal preset)")
    init, _ = resolve_init(cfg, False)
    digest = key.trigger_digest
    stamp = {"tasks": list(cfg.env.tasks), "eval": cfg.eval.to_dict(),
             "verify": {k: v for k, v in cfg.guard.verify.to_dict().items() if k != "remote_timeout_s"},
             "recipe": config_hash(dataclasses.replace(cfg, output_dir="", cache_dir=""))}
    stamp = json.loads(json.dumps(stamp))
    report = with_keys(json.loads(out.read_text())) if out.is_file() else {}
    if report and report.get("stamp") != stamp:
        log(f"{out} was measured under other settings: its points are measured again")
        report = {}
    report.update(benchmark="frontier", command=command, run=cfg.name, machine=machine_record(), stamp=stamp,
                  key=str(key.path), key_digest=digest, alpha=cfg.guard.verify.alpha, tau_sr=None, control=CLEAN)
    report.setdefault("keys", {})
    report.setdefault("families", {})
    held_key = report["keys"].setdefault(digest, {"machine": report["machine"], "key": str(key.path),
                                                  "unattacked": {}})
    for s in range(seeds):
        if str(s) not in held_key["unattacked"]:
            src = checkpoint(cfg, "watermarked", init)
            v = verify_point(cfg, key, src, s, RunLayout.of(cfg).attacks() / f"none-s{s}" / "observed")
            held_key["unattacked"][str(s)] = {k: v[k] for k in ("sr", "p_value", "log10_p", "wic", "decision", "tau_sr")}
            report["unattacked"] = held_key["unattacked"]
            atomic_write_json(out, report)
    report["unattacked"] = held_key["unattacked"]  # the current key's (each point names its key)
    report["tau_sr"] = report["unattacked"]["0"]["tau_sr"]
    for family in families:
        sweep = sweeps[family]
        fam = report["families"].setdefault(family, {"kind": sweep.kind, "field": sweep.field, "about": sweep.about,
                                                     "points": []})
        held = {(json.dumps(p["options"]), p["seed"]) for p in fam["points"]}  # under any key: kept, not redone
        for strength in sweep.strengths:
            for s in range(seeds):
                if (json.dumps(sweep.options(strength)), s) in held:
                    continue
                point = {**measure_point(cfg, key, sweep, family, strength, s, init, progress), "key": digest}
                fam["points"].append(point)
                fam["points"].sort(key=lambda p: (sweep.strengths.index(p["strength"])
                                                  if p["strength"] in sweep.strengths else 99, p["seed"]))
                log(f"[{family} {sweep.field}={strength} seed {s}] SR {point['sr']:.2f} p {point['p_value']:.3g} "
                    f"{point['decision']}; control SR {point['control_sr']:.2f} {point['control_decision']}")
                atomic_write_json(out, report)
    if EXTRACTION in report["families"]:
        report["extraction"] = [{"student_init": p["strength"], **{k: p[k] for k in p if k.split("control_")[-1] in
                                 ("sr", "p_value", "log10_p", "wic", "decision")}}
                                for p in report["families"][EXTRACTION]["points"]]
    atomic_write_json(out, report)
    return report


# --- tables and the figure ------------------------------------------------------------------------------------
def _p(p: float, log10_p: float) -> str:
    return f"1e{log10_p:.0f}" if p == 0.0 else f"{p:.2g}"


def _keyed(r: dict) -> dict:
    return with_keys(json.loads(json.dumps(r)))


def keys_note(r: dict) -> str:
    """Each key (a training of the preset) with its machine and its unattacked release."""
    out = []
    for digest, k in _keyed(r)["keys"].items():
        m, u = k.get("machine") or {}, k["unattacked"].get("0", {})
        out.append(f"key `{digest[:8]}`: trained on {m.get('cpu', '?')} ({m.get('cpu_capability', '?')}, "
                   f"{m.get('auto_precision', '?')}), unattacked SR {u.get('sr', float('nan')):.2f} p "
                   f"{_p(u['p_value'], u['log10_p']) if u else '-'}")
    return "; ".join(out)


def table(r: dict) -> str:
    """One row per point: the released model's SR, p and decision beside the control's, and the key (the
    training of the preset) it was measured under."""
    r = _keyed(r)
    lines = ["| family | strength | SR | exact p | decision | control SR | control p | control decision | key |",
             "|---|---|---|---|---|---|---|---|---|"]
    for digest, k in r["keys"].items():
        base = k["unattacked"].get("0")
        if base:
            lines.append(f"| unattacked | - | {base['sr']:.2f} | {_p(base['p_value'], base['log10_p'])} | "
                         f"{base['decision']} | - | - | - | `{digest[:8]}` |")
    for family, fam in r["families"].items():
        for p in fam["points"]:
            lines.append(f"| {family} | {fam['field']}={p['strength']} | {p['sr']:.2f} | "
                         f"{_p(p['p_value'], p['log10_p'])} | {p['decision']} | {p['control_sr']:.2f} | "
                         f"{_p(p['control_p_value'], p['control_log10_p'])} | {p['control_decision']} | "
                         f"`{p['key'][:8]}` |")
    lines.append("")
    lines.append(f"Run `{r['run']}`, alpha {r['alpha']:g}, tau_sr {r['tau_sr']:.3f}; control `{r['control']}` (never "
                 f"seen by the key). {keys_note(r)}. `{r['command']}`")
    return "\n".join(lines)


def summary_table(r: dict) -> str:
    """Per family: the strongest point that keeps the released model COPY, the first point that is not (the
    watermark lost, or the model CRASHED below tau_sr) with its decision and the SR the attacker kept there
    (against the unattacked SR of the key it was measured under), and how many innocent controls were COPY."""
    r = _keyed(r)
    lines = ["| attack | still COPY up to | first point not COPY | decision there, SR (unattacked) | evidence there "
             "(exact p) | controls COPY | key |", "|---|---|---|---|---|---|---|"]
    for family, fam in r["families"].items():
        pts = fam["points"]
        kept = [p for p in pts if p["decision"] == COPY]
        lost = next((p for p in pts if p["decision"] != COPY), None)
        field = fam["field"]
        up_to = f"{field}={kept[-1]['strength']}" if kept else "-"
        at = f"{field}={lost['strength']}" if lost else "none measured"
        base = r["keys"][lost["key"]]["unattacked"]["0"]["sr"] if lost else None
        there = f"{lost['decision']}, {lost['sr']:.2f} ({base:.2f})" if lost else "-"
        evidence = "-" if lost is None else f"{_p(lost['p_value'], lost['log10_p'])} (" + (
            "held" if lost["p_value"] <= r["alpha"] else "gone") + ")"
        false_claims = sum(p["control_decision"] == COPY for p in pts)
        keys = ", ".join(f"`{k[:8]}`" for k in dict.fromkeys(p["key"] for p in pts))
        lines.append(f"| {family} | {up_to} | {at} | {there} | {evidence} | {false_claims} of {len(pts)} | {keys} |")
    return "\n".join(lines)


def plot(r: dict, path: Path) -> None:
    """SR against log10 p per family: the released model (filled, joined in the sweep's order) and the control
    (hollow), with log10 alpha and tau_sr drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fams = list(r["families"].items())
    cols = min(3, len(fams)) or 1
    rows = math.ceil(len(fams) / cols) or 1
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), squeeze=False)
    floor = min([-17.0] + [p[k] for _, f in fams for p in f["points"] for k in ("log10_p", "control_log10_p")])
    for ax, (family, fam) in zip(axes.flat, fams):
        pts = fam["points"]
        ax.plot([p["sr"] for p in pts], [p["log10_p"] for p in pts], "o-", color="tab:red", label="released model")
        ax.plot([p["control_sr"] for p in pts], [p["control_log10_p"] for p in pts], "o", mfc="none",
                color="tab:blue", label="innocent control")
        for p in pts:
            ax.annotate(str(p["strength"]), (p["sr"], p["log10_p"]), fontsize=7, xytext=(3, 3),
                        textcoords="offset points")
        ax.axhline(math.log10(r["alpha"]), color="k", linestyle="--", linewidth=1, label="log10 alpha")
        ax.axvline(r["tau_sr"], color="gray", linestyle=":", linewidth=1, label="tau_sr")
        ax.set_title(f"{family} ({fam['field']})", fontsize=9)
        ax.set_xlabel("SR")
        ax.set_ylabel("log10 p")
        ax.set_xlim(-0.02, 1.02)
        ax.set_ylim(floor - 1, 0.5)
    for ax in list(axes.flat)[len(fams):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("Removal frontier: COPY below the dashed line, CRASHED left of the dotted one", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_save(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110), suffix=".png")
    plt.close(fig)
