"""The benign study (benchmarks/benign.py): the clean model's SR per task against the scripted expert. Its tables (its run is still in the benchmark script, not yet moved here)."""

from __future__ import annotations

from guardvla.experiments import ci, pct

def table(reports: list[tuple[str, dict]]) -> str | None:
    """(label, benign report) pairs -> the SR table (the first report's tasks and expert)."""
    rows = reports
    if not rows:
        return None
    r0 = rows[0][1]
    tasks = r0["tasks"]
    head = "| model | " + " | ".join(tasks) + " | overall (95% CI) | train min | train steps/s | rollout steps/s |"
    sep = "|" + "---|" * (len(tasks) + 5)
    lines = [head, sep]
    for label, r in rows:
        cells = [pct(r["per_task"][t]["sr_clean"]) for t in tasks]
        lines.append(f"| clean `{r['config']['model']['family']}`, {label}, {r['train_steps']:,} steps | "
                     + " | ".join(cells)
                     + f" | {pct(r['sr_clean'])} {ci(r['sr_clean_ci95'])} | {r['train_minutes']:.1f} | "
                     f"{r['train_steps_per_second']:.2f} | {r['rollout_steps_per_second']:.0f} |")
    lines.append("| scripted expert | " + " | ".join(pct(r0["per_task"][t]["sr_expert"]) for t in tasks)
                 + f" | {pct(r0['sr_expert'])} | - | - | - |")
    lines.append("")
    lines.append(f"{r0['rollouts_per_task']} rollouts per task from unseen initial states "
                 f"(seed {r0['config']['eval']['init_seed']}); base model: {r0['base'].get('train_minutes', 0):.1f} "
                 f"min of pretraining on {len(r0['base'].get('tasks', []))} other tasks.")
    return "\n".join(lines)


def values(r: dict) -> dict[str, str]:
    """The numbers docs/results.md quotes from a benign report: ``sr`` and ``expert`` overall, per task
    ``<task>.sr`` and ``<task>.expert`` (as percentages), ``train_minutes``."""
    out = {"sr": pct(r["sr_clean"]), "expert": pct(r["sr_expert"]), "train_minutes": f"{r['train_minutes']:.1f}"}
    for t, v in r["per_task"].items():
        out[f"{t}.sr"], out[f"{t}.expert"] = pct(v["sr_clean"]), pct(v["sr_expert"])
        out[f"{t}.gap"] = pct(1 - v["sr_clean"])
    return out
