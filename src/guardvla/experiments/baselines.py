"""The conventional baselines (benchmarks/baselines.py): fingerprinting and adversarial examples. The models they
score and the table of their report (the scoring loop is still in the benchmark script)."""

from __future__ import annotations

import json
from pathlib import Path

from guardvla.guard.plan import model_plan, roles_where
from guardvla.run.pipeline import resolve_init
from guardvla.stages.protect import model_path
from guardvla.stages.method import run_dir

CONTROL = "control"
"""The label of an innocent model put through a robustness row's attack (not a plan role; innocent)."""
INNOCENT_ROLES = (*roles_where(innocent=True), CONTROL)


def suspects(cfg, robustness: Path) -> list[dict]:
    """name, role, checkpoint and GuardVLA's record for every model of the demo's plan and every attack of a
    robustness report (its seed-0 model; an attack of an innocent source is a ``control``)."""
    init, _ = resolve_init(cfg, False)
    out = []
    for m in model_plan(cfg.guard, cfg.seed):
        rec = run_dir(cfg) / "verify" / m.name / "result.json"
        r = json.loads(rec.read_text()) if rec.is_file() else {}
        out.append({"name": m.name, "role": m.role, "checkpoint": str(model_path(cfg, m, init)),
                    "guardvla": {"sr": r.get("sr"), "wic": r.get("wic"), "decision": r.get("decision")}})
    rows = json.loads(robustness.read_text())["attacks"] if robustness.is_file() else []
    for row in rows:
        if not row.get("attack"):
            continue
        s0 = next((s for s in row["per_seed"] if s["seed"] == 0), None)
        if s0 and Path(s0["checkpoint"]).is_dir():
            role = "attacked" if row.get("source", "watermarked") == "watermarked" else CONTROL
            out.append({"name": row["name"], "role": role, "checkpoint": s0["checkpoint"],
                        "guardvla": {"sr": s0["sr"], "wic": s0["wic"], "decision": s0["decision"]}})
    return out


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
                 f"{', '.join(b['adversarial']['false_claims']) or 'none'}"
                 + (f"; GuardVLA {', '.join(r['guardvla']['false_claims']) or 'none'}" if "guardvla" in r else "")
                 + ". Attacked models GuardVLA decides COPY "
                 f"that a baseline misses: fingerprint {', '.join(b['fingerprint']['missed']) or 'none'}; "
                 f"adversarial {', '.join(b['adversarial']['missed']) or 'none'}. {r['queries']} queries per "
                 f"baseline, {r['minutes']:.0f} min in all. `{r['command'].strip()}`")
    return "\n".join(lines)
