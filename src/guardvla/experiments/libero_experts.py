"""The LIBERO scripted experts (benchmarks/libero_experts.py): success per task. Its tables (its run is still in the benchmark script, not yet moved here)."""

from __future__ import annotations

from guardvla.experiments import pct

def table(r: dict) -> str | None:
    """Per LIBERO task: the scripted expert's success over the fixed init states; then each suite's overall."""
    lines = ["| task | instruction | success | init states | grasp plans tried (mean) | min |", "|---|---|---|---|---|---|"]
    for task, t in r["per_task"].items():
        tried = sum(e["tried"] for e in t["episodes"]) / len(t["episodes"])
        lines.append(f"| `{task}` | {t['instruction']} | {pct(t['success_rate'])} | {t['inits']} | {tried:.2f} | "
                     f"{t['minutes']:.1f} |")
    lines.append("")
    lines.append("Overall: " + "; ".join(f"{s} {pct(v)} over {r['measured'][s]['episodes']} episodes of "
                                         f"{r['measured'][s]['tasks']} of its {r['measured'][s]['of']} tasks"
                                         for s, v in r["overall"].items()) + f". `{r['command'].strip()}`"
                 + "".join(f", with `{m['command']}`" for m in r.get("merged_from", []) if m["tasks"]))
    return "\n".join(lines)
