"""The conventional baselines (benchmarks/baselines.py): fingerprinting and adversarial examples. Its tables (its run is still in the benchmark script, not yet moved here)."""

from __future__ import annotations

def table(r: dict) -> str | None:
    """Per model: the two baselines' scores (and whether each claims it) beside GuardVLA's WIC and decision."""
    lines = ["| model | role | fingerprint similarity | fingerprint matching rate | adversarial ASR | "
             "GuardVLA WIC (decision) |", "|---|---|---|---|---|---|"]

    def mark(b):
        return " (claims)" if b["claims"] else ""

    for m in r["models"]:
        f, a, g = m["baselines"]["fingerprint"], m["baselines"]["adversarial"], m["guardvla"]
        wic = "-" if g["wic"] is None else f"{g['wic']:.4f} ({g['decision']})"
        lines.append(f"| {m['name']} | {m['role']} | {f['similarity']:.4f}{mark(f)} | {f['matching_rate']:.3f} | "
                     f"{100 * a['asr']:.1f}%{mark(a)} | {wic} |")
    lines.append("")
    b = r["baselines"]
    lines.append("A baseline claims a model when its score exceeds both null models' (the references GuardVLA's "
                 "tau_wic comes from): fingerprint bar " f"{b['fingerprint']['null_max']:.4f}, adversarial bar "
                 f"{100 * b['adversarial']['null_max']:.1f}%. False claims on innocent models: fingerprint "
                 f"{', '.join(b['fingerprint']['false_claims']) or 'none'}; adversarial "
                 f"{', '.join(b['adversarial']['false_claims']) or 'none'}. Attacked models GuardVLA decides COPY "
                 f"that a baseline misses: fingerprint {', '.join(b['fingerprint']['missed']) or 'none'}; "
                 f"adversarial {', '.join(b['adversarial']['missed']) or 'none'}. {r['queries']} queries per "
                 f"baseline, {r['minutes']:.0f} min in all. `{r['command'].strip()}`")
    return "\n".join(lines)
