"""The trigger-module ablation (benchmarks/ablation.py). Its tables (its run is still in the benchmark script, not yet moved here)."""

from __future__ import annotations

def table(r: dict) -> str | None:
    """Per trigger module: trainable parameters and WIC (mean +- spread over co-training seeds) per model."""
    names = list(r["modules"][0]["wic"])
    lines = ["| trigger module | trainable params | " + " | ".join(
        f"{n} ({r['modules'][0]['wic'][n]['role']})" for n in names) + " | co-training min |",
        "|---|---|" + "---|" * len(names) + "---|"]
    for m in r["modules"]:
        cells = [f"{100 * m['wic'][n]['mean']:.2f} +- {100 * m['wic'][n]['std']:.2f}" for n in names]
        lines.append(f"| {m['module']} | {m['trainable_params']:,} | " + " | ".join(cells)
                     + f" | {m['cotrain_minutes']:.1f} |")
    lines.append("")
    lines.append(f"WIC in %, mean +- standard deviation over co-training seeds {r['modules'][0]['seeds']}; "
                 f"co-trained on {r['positive']} against {', '.join(r['negatives'])}; the other models were never "
                 f"seen by the trigger modules. `{r['command'].strip()}`")
    return "\n".join(lines)


UNSEEN_ROLES = ("heldout-clean", "null-clean", "null-noise", "other-owner", "base")


def values(r: dict) -> dict[str, str]:
    """The numbers docs/ablation.md quotes: per module, the highest WIC of a model the trigger modules never saw
    (over every seed: ``<module>.unseen_max``, with ``_model`` and ``_seed``) and the range of those models' means
    over seeds (``<module>.unseen_mean_min`` / ``_max``)."""
    roles = {n: v["role"] for n, v in r["modules"][0]["wic"].items()}
    unseen = [n for n, role in roles.items() if role in UNSEEN_ROLES]
    out = {}
    for m in r["modules"]:
        mod = m["module"]
        runs = [v for v in r["runs"].values() if v["module"] == mod]
        top, model, seed = max((v["wic"][n], n, v["seed"]) for v in runs for n in unseen)
        means = [m["wic"][n]["mean"] for n in unseen]
        out.update({f"{mod}.unseen_max": f"{top:.3f}", f"{mod}.unseen_max_model": model,
                    f"{mod}.unseen_max_seed": str(seed), f"{mod}.unseen_mean_min": f"{min(means):.3f}",
                    f"{mod}.unseen_mean_max": f"{max(means):.3f}"})
    return out
