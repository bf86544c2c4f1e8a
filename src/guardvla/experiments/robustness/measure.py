"""One attacked model per row and seed, verified; a row's summary over seeds and its fine-tuning curves."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from guardvla.attacks import AttackContext, attack_config, attack_digest, create_attack, run_attack
from guardvla.experiments.robustness.keys import verification_suite
from guardvla.experiments.robustness.rows import ROWS
from guardvla.guard.key import base_suite
from guardvla.guard.verdict import decide
from guardvla.guard.verify import observe, verify
from guardvla.io import atomic_save, atomic_write_json
from guardvla.run.layout import RunLayout
from guardvla.training.trainer import snapshots


def seed_config(cfg, seed: int):
    """The run config whose benign mode starts from seed ``seed``'s own initial states."""
    return dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, init_seed=cfg.eval.init_seed + 1000 * seed))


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
    v, _ = verify(ckpt, key, scfg, obs, cache=cache / f"scores-{key.trigger_digest}.npy")  # covering keys share it
    main = key.thresholds_for(base_suite(v.details["verification_suite"])).tau_wic  # without the input condition
    return {"seed": seed, "checkpoint": str(ckpt), "sr": v.sr, "wic": v.wic, "decision": v.decision,
            "tau_sr": v.tau_sr, "tau_wic": v.tau_wic, "calibration_suite": v.details["calibration_suite"],
            "decision_suite_thresholds": decide(v.sr, v.tau_sr, wic=v.wic, tau_wic=main),
            "p_value": v.p_value, "log10_p": v.details["log10_p"], "null_rank_p": v.rank_p,
            "rollout_seconds": v.timings["rollout_seconds"]}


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
