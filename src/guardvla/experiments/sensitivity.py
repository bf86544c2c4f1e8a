"""The sensitivity study (the paper's Appendix E, Figure 6): WIC against lambda, the triplet margin and the
message length. Lambda in both placements: ``lam`` weighs the triplet loss (Eq. 9, ``lam_on='triplet'``),
``lam_cls`` the classification loss (the appendix's wording, ``lam_on='cls'``).

On the demo run (runs/<preset>, made by ``guardvla demo`` if missing), one co-training per (parameter value,
seed) with the demo's co-training config and negatives and that one field changed (stages/study.py), every model
scored on the trigger queries its verification recorded; a sweep's default value is the same co-training in
every sweep, run once per seed (``same_run_as``). The message length changes the data, not the co-training:
each other length is a demo of its own (runs/<preset>-msg<L>: the owner's secret and the noise secrets (and the
decoy's) have L bits; the clean models, which no secret touches, are linked from the preset's run; no other
owner), then co-trained per seed the same way. ``run`` writes the report after every run (resumable per run
measured on the same models, stages/study.py; a run on other models, swept in this call or not, goes aside
under ``earlier_models``) and ``finish`` the summary and the figure (WIC of the watermarked,
clean, noise and never-seen models against each parameter: percent, mean +- std over seeds; and on a log axis,
the mean and the min-max band over seeds, where the innocent models' orders of magnitude show).
``benchmarks/sensitivity.py`` is its command line.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

from guardvla.config import apply_overrides
from guardvla.io import atomic_write_json
from guardvla.stages.study import cotrain_and_score, held, open_report, run_models_digest, study_context
from guardvla.stages.method import link_models

PLACEMENT = {"lam": "triplet", "lam_cls": "cls"}
"""The lambda sweeps and the loss each puts lambda on (guard/trigger.py)."""
SCORED = ("watermarked", "clean-1", "noise-1", "heldout-clean-1", "null-noise-1")
CURVES = {"watermarked": "watermarked", "clean-1": "clean (co-training)", "noise-1": "noise (co-training)",
          "heldout-clean-1": "clean, never seen", "null-noise-1": "noise, never seen"}


def changes_of(param: str, value: float) -> dict:
    """The co-training fields a sweep point sets: lambda and its placement for the lambda sweeps."""
    return {"lam": value, "lam_on": PLACEMENT[param]} if param in PLACEMENT else {param: value}


def default_twin(runs: dict, param: str, value: float, seed: int, models: str, defaults: dict) -> str | None:
    """The run already made of the default configuration with this seed on these models, when ``value`` is
    ``param``'s default (every sweep's default is the same co-training)."""
    if value != defaults.get(param):
        return None
    return next((t for t, r in runs.items() if r["seed"] == seed and r.get("models") == models
                 and r["value"] == defaults.get(r["param"])), None)


def summarize(runs: dict) -> dict:
    import numpy as np

    out: dict = {}
    for r in runs.values():
        out.setdefault(r["param"], {}).setdefault(str(r["value"]), []).append(r["wic"])
    table = {}
    for param, by_value in out.items():
        rows = []
        for value, wics in sorted(by_value.items(), key=lambda kv: float(kv[0])):
            rows.append({"value": float(value), "seeds": len(wics),
                         "wic": {n: {"mean": float(np.mean([w[n] for w in wics])),
                                     "std": float(np.std([w[n] for w in wics])),
                                     "min": float(np.min([w[n] for w in wics])),
                                     "max": float(np.max([w[n] for w in wics]))} for n in wics[0]}})
        table[param] = rows
    order = [*PLACEMENT, "margin", "message_bits"]  # the lambdas first, then the rest as they ran
    return dict(sorted(table.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)))


def plot(table: dict, defaults: dict, path: Path) -> None:
    """WIC against each parameter: percent on a linear axis (top, band: mean +- std over seeds), and on a log
    axis (bottom, band: min to max over seeds), where the innocent models' orders of magnitude show."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2, len(table), figsize=(5 * len(table), 6.4), squeeze=False, sharex="col")
    for col, (param, rows) in enumerate(table.items()):
        x = np.array([r["value"] for r in rows])
        for name, label in CURVES.items():
            w = {k: np.array([r["wic"][name][k] for r in rows]) for k in ("mean", "std", "min", "max")}
            top, bottom = axes[0][col], axes[1][col]
            top.plot(x, 100 * w["mean"], marker="o", label=label)
            top.fill_between(x, 100 * np.clip(w["mean"] - w["std"], 0, 1), 100 * np.clip(w["mean"] + w["std"], 0, 1),
                             alpha=0.2)
            bottom.plot(x, w["mean"], marker="o", label=label)
            bottom.fill_between(x, w["min"], w["max"], alpha=0.2)
        for ax in axes[:, col]:
            if defaults.get(param) is not None:
                ax.axvline(defaults[param], color="grey", ls=":", lw=1)
            if param != "message_bits":
                ax.set_xscale("log")
            ax.set_xticks(x)
            ax.set_xticklabels([f"{v:g}" for v in x])
            ax.minorticks_off()
        axes[0][col].set_ylabel("WIC (%)")
        axes[0][col].set_ylim(-3, 103)
        axes[1][col].set_yscale("log")
        axes[1][col].set_ylim(1e-5, 1.5)
        axes[1][col].set_ylabel("WIC (log scale)")
        axes[1][col].set_xlabel({"lam": "lambda on the triplet loss", "lam_cls": "lambda on the classification loss",
                                 "margin": "triplet margin alpha",
                                 "message_bits": "message length (bits)"}.get(param, param))
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, path)


def message_run(cfg, length: int):
    """The run config of a demo whose secrets have ``length`` bits (clean models linked from ``cfg``'s run)."""
    secret = ("01" * length)[:length]
    options = [o for o in cfg.guard.carrier_options if not o.startswith("message_bits=")] + [f"message_bits={length}"]
    run = apply_overrides(cfg, [f"name={cfg.name}-msg{length}", f"guard.owner_secret={secret}",
                                f"guard.carrier_options={','.join(options)}", "guard.plan.other_owner="])
    link_models(cfg, run, ("clean-1", "null-clean-1", "heldout-clean-1"))
    return run


def run(cfg, out: Path, sweeps: dict[str, list[float]], seeds: list[int], argv: list[str], plot_path: Path,
        progress: bool = True, log: Callable[[str], None] = print) -> dict:
    """Every (seed, parameter, value) of ``sweeps`` (seeds outermost: a stopped run has every value once)."""
    ctx = study_context(cfg, SCORED, progress=progress)
    report = open_report(out, "sensitivity", argv, ctx)
    bits = cfg.guard.carrier_config().message_bits
    cc = cfg.guard.cotrain
    defaults = {**{p: cc.lam if cc.lam_on == on else None for p, on in PLACEMENT.items()}, "margin": cc.margin,
                "message_bits": bits}
    report["defaults"] = defaults
    runs = report["runs"]
    for tag, r in list(runs.items()):  # every run on this run's models, swept now or not: others go aside
        if r["param"] != "message_bits" or r["value"] == bits:  # (other lengths are demos of their own)
            held(report, tag, ctx.models_digest)
    contexts = {bits: ctx}  # a message length's context is loaded only when one of its runs is to be made
    runs_of = {bits: cfg}  # and its run config made once

    def context(length: int):
        if length not in contexts:  # runs that length's demo first if it is missing
            contexts[length] = study_context(runs_of[length], SCORED, progress=progress)
        return contexts[length]

    for seed in seeds:
        for param, values in sweeps.items():
            for value in values:
                tag = f"{param}={value:g}-s{seed}"
                length, changes = bits, changes_of(param, value)
                if param == "message_bits":  # other models: the run's plan trained with that message length
                    length, changes = int(value), {}
                    if length not in runs_of:
                        runs_of[length] = message_run(cfg, length)
                digest = contexts[length].models_digest if length in contexts else \
                    run_models_digest(runs_of[length], SCORED)  # None: that length's demo is still to run
                if held(report, tag, digest or context(length).models_digest):
                    continue
                c = context(length)
                twin = default_twin(runs, param, value, seed, c.models_digest, defaults)
                if twin is not None:  # the default configuration, co-trained already under another sweep
                    runs[tag] = {**runs[twin], "param": param, "value": value, "same_run_as": twin}
                    log(f"[{tag}] the same co-training as {twin}")
                    continue
                r = cotrain_and_score(c, progress=progress, seed=seed, **changes)
                runs[tag] = {"param": param, "value": value, "seed": seed, "models": c.models_digest,
                             "cotrain_seconds": r["cotrain_seconds"], "wic": r["wic"]}
                log(f"[{tag}] " + ", ".join(f"{n} {w:.4f}" for n, w in r["wic"].items()))
                report["sweeps"] = summarize(runs)
                atomic_write_json(out, report)
    finish(report, out, plot_path)
    return report


def finish(report: dict, out: Path, plot_path: Path) -> None:
    """The sweeps summarized from the report's runs, the report written and the plot drawn."""
    report["sweeps"] = summarize(report["runs"])
    atomic_write_json(out, report)
    plot(report["sweeps"], report["defaults"], plot_path)


# --- tables -----------------------------------------------------------------------------------------------
def table(r: dict) -> str | None:
    """Per swept parameter and value: WIC (mean +- spread over co-training seeds) of each scored model."""
    if not r.get("sweeps"):
        return None
    first = next(iter(r["sweeps"].values()))[0]
    names = list(first["wic"])
    lines = ["| parameter | value | seeds | " + " | ".join(names) + " |", "|---|---|---|" + "---|" * len(names)]
    for param, rows in r["sweeps"].items():
        for row in rows:
            mark = " (default)" if row["value"] == r["defaults"].get(param) else ""
            cells = [f"{100 * row['wic'][n]['mean']:.2f} +- {100 * row['wic'][n]['std']:.2f}" for n in names]
            lines.append(f"| {param} | {row['value']:g}{mark} | {row['seeds']} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"WIC in %, mean +- standard deviation over co-training seeds; heldout-clean-1 and null-noise-1 were "
                 f"never seen by the trigger modules. `{r['command'].strip()}`")
    return "\n".join(lines)
