"""Studies of the method, each as typed rows (what is trained and measured), ``run()`` and ``table()``; the scripts
under ``benchmarks/`` are thin entry points over them, and ``benchmarks/render_tables.py`` puts each study's
tables (functions of its results file) into the docs.

Studies: evidence (the exact p-value on fresh models), fuzz (bad inputs at every boundary), robustness (post-release
attacks) and robustness_parts (which part an attack changed), verification (the paper's detectors on the full
plan), causal (the keyed-head imprint against the paper's recipe), sensitivity (lambda, margin, message length),
behavior (the behaviour-level watermark), families (the compact families), libero (the job on LIBERO), precision
(steps per second per precision), audit_load (the audit server under load), surrogate (the attacker's view of the
surrogate attack), gpu_scale (the GPU path), fresh_clone (the README's commands from a fresh clone), warp_oft (the
paper's Table 7), paper (the paper's tables beside ours, docs/paper.md).
"""

from __future__ import annotations

from guardvla.guard.report import fmt_p


def pct(x: float | None) -> str:
    """0.925 -> '92.5%' (a whole percent without '.0'); None -> '-'."""
    return "-" if x is None else f"{100 * x:.1f}%".replace(".0%", "%")


def ci(interval) -> str:
    """(lo, hi) -> '[lo, hi]' in whole percents."""
    return f"[{100 * interval[0]:.0f}, {100 * interval[1]:.0f}]"


def model_rows(models: list[dict], other_key: list[dict] = (), label: str = "model") -> list[str]:
    """A | model | role | SR | (exact p-value) | WIC | decision | table, then the rows under the other owner's key."""
    rows = list(models) + [dict(m, name=m["name"] + ", under the other owner's key") for m in other_key]
    if any(m.get("p_value") is not None and "log10_p" in m for m in rows):  # decided by the exact test

        return [f"| {label} | role | SR | exact p-value | WIC (paper's reading) | decision |",
                "|---|---|---|---|---|---|"] + [
            f"| {m['name']} | {m['role']} | {pct(m['sr'])} | {fmt_p(m['p_value'], m['log10_p'])} | "
            f"{m['wic']:.4f} ({m.get('wic_decision', '-')}) | {m['decision']} |" for m in rows]
    return [f"| {label} | role | SR | WIC | decision |", "|---|---|---|---|---|"] + [
        f"| {m['name']} | {m['role']} | {pct(m['sr'])} | {m['wic']:.4f} | {m['decision']} |" for m in rows]
