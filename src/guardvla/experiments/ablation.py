"""The trigger-module ablation (benchmarks/ablation.py). Its tables (its run is still in the script: issue 34 moves it here)."""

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
