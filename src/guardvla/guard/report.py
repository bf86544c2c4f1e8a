"""Verification reports: a Markdown (or HTML) page with plots, and the paper's Table 2 as text."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any, Sequence

import markdown
import numpy as np

from guardvla.guard.verdict import COPY, CRASHED, INCONCLUSIVE, UNWATERMARKED, Verdict
from guardvla.io import atomic_save, atomic_write_text


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(plt, fig, ax, title: str, path: Path) -> None:
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_save(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110), suffix=".png")
    plt.close(fig)


def plot_scores(path: Path, scores: np.ndarray, reference_histogram: Sequence[int], tau: float, title: str) -> None:
    """The suspect's per-query scores against the pooled reference (null) distribution."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    edges = np.linspace(0, 1, len(reference_histogram) + 1)
    ref = np.asarray(reference_histogram, dtype=float)
    if ref.sum() > 0:
        ax.stairs(ref / ref.sum(), edges, label="reference (null models)", color="tab:gray", fill=True, alpha=0.5)
    sus = np.histogram(scores, bins=edges)[0].astype(float)
    ax.stairs(sus / max(sus.sum(), 1), edges, label="suspect", color="tab:red", linewidth=2)
    ax.axvline(tau, color="k", linestyle="--", label=f"tau_wic = {tau:.3f}")
    ax.set_xlabel("per-query watermark probability")
    ax.set_ylabel("fraction of queries")
    _finish(plt, fig, ax, title, path)


def plot_sr(path: Path, per_task: dict[str, dict[str, float]], tau_sr: float, title: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.0))
    names = list(per_task)
    ax.bar(range(len(names)), [per_task[n]["sr"] for n in names], color="tab:blue")
    ax.axhline(tau_sr, color="k", linestyle="--", label=f"tau_sr = {tau_sr:.3f}")
    ax.set_xticks(range(len(names)), names, rotation=15, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    _finish(plt, fig, ax, title, path)


def fmt_p(p: float | None, log10_p: float | None = None) -> str:
    """A p-value for a table: 3 significant digits, or 1e-N when it is below float range."""
    if p is None:
        return "-"
    if p == 0.0 and log10_p is not None:
        return f"1e{log10_p:.0f}"
    return f"{p:.3g}"


def table(rows: Sequence[dict[str, Any]]) -> str:
    """Rows with name, role, sr, wic, decision (and p_value) -> a Markdown table (the paper's Table 2 layout,
    with the exact p-value where the key has one)."""
    out = ["| model | role | SR | p-value | WIC (paper's reading) | decision |", "|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['name']} | {r['role']} | {r['sr']:.3f} | {fmt_p(r.get('p_value'), r.get('log10_p'))} | "
                   f"{r['wic']:.4f} | {r['decision']} |")
    return "\n".join(out)


def _evidence_lines(v: Verdict) -> list[str]:
    ev, c = v.details.get("evidence"), v.details.get("commitment") or {}
    if not ev:
        return [f"- decided by {v.rule}: this key has no exact test (guard/evidence.py)"]
    tests = v.details.get("tests_counted") or 1
    parts = v.details.get("tests_breakdown") or {}
    counted = (f" ({parts['committed_keys']} committed key(s) x {parts['earlier_verifications'] + 1} "
               "verification(s) of this suspect)") if parts else ""
    commitment = (f"- commitment sha256:{c['digest'][:16]} of {c.get('dated_at', c['committed_at'])} "
                  f"({c['time_source']})"
                  + ("" if c.get("supports_claim") else f": does not support a claim ({'; '.join(c['problems'])})")
                  if c.get("present") else f"- {'; '.join(c.get('problems') or ['no commitment recorded'])}")
    return [f"- **exact p-value {fmt_p(ev['p_value'], ev['log10_p'])}** (log10 {ev['log10_p']:.1f}) against alpha "
            f"{ev['alpha']:g}" + (f" / {tests} tests{counted} = {ev['alpha'] / tests:.3g}" if tests > 1 else "")
            + f", from {ev['queries']} queries ({ev['frames']} observations with and without the "
            f"secret): {ev['fraction']:.3f} of the suspect's response to the secret lies in the key's "
            f"{ev['k']}-of-{ev['dim']}-dimensional subspace (innocent models: Beta({ev['k']}/2, "
            f"{ev['dim'] - ev['k']}/2), mean {ev['null_mean']:.3f})",
            f"- assumption: {ev['assumption']}", commitment]


DECISION_COLOURS = {COPY: "#b3261e", UNWATERMARKED: "#1e7b34", CRASHED: "#6b6b6b", INCONCLUSIVE: "#8a6d00"}
STYLE = """body{font-family:Helvetica,Arial,sans-serif;max-width:880px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0}th,td{border:1px solid #ccc;padding:4px 10px;text-align:left}
th{background:#f3f3f3}img{max-width:100%;margin:0.5em 0}code{background:#f3f3f3;padding:0 3px}
.decision{display:inline-block;color:#fff;font-size:1.6em;font-weight:bold;padding:6px 18px;border-radius:6px}"""


def to_html(v: Verdict, markdown_text: str) -> str:
    """The report's Markdown as a standalone HTML page (Markdown's own renderer, tables included), the decision
    as a coloured badge."""
    decision = v.decision
    badge = (f'<p><span class="decision" id="decision" style="background:{DECISION_COLOURS.get(decision, "#333")}">'
             f'{html.escape(decision)}</span></p>')
    text = markdown_text.replace(f"**Decision: {decision}**", "<!--decision-->", 1)
    body = markdown.markdown(text, extensions=["tables"], output_format="html")
    body = body.replace("<p><!--decision--></p>", badge).replace("<!--decision-->", badge)
    title = html.escape(f"Verification of {v.suspect}: {decision}")
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{title}</title>'
            f"<style>{STYLE}</style></head>\n<body>\n{body}\n</body></html>\n")


def _sr_lines(v: Verdict) -> list[str]:
    d = v.details
    return [f"# Verification of {v.suspect}", "", f"**Decision: {v.decision}**", "",
            f"- SR {v.sr:.3f} (95% CI {d['sr_ci95'][0]:.3f}-{d['sr_ci95'][1]:.3f}) over "
            f"{d['rollouts']} rollouts; tau_sr {v.tau_sr:.3f} (p_min {d['p_min']:.3f})"]


def write_report(folder: Path, v: Verdict, scores: np.ndarray, reference_histogram: Sequence[int],
                 fmt: str = "md") -> Path:
    """report.md (or report.html) with the two plots, next to result.json."""
    folder, d = Path(folder), v.details
    if v.mode == "remote-infer":
        return _write(folder, v, _infer_only_lines(folder, v), fmt)
    plot_scores(folder / "scores.png", scores, reference_histogram, v.tau_wic, f"{v.suspect}: trigger-mode scores")
    plot_sr(folder / "sr.png", d["per_task"], v.tau_sr, f"{v.suspect}: benign-mode SR per task")
    lines = [
        *_sr_lines(v),
        *_evidence_lines(v),
        f"- WIC {v.wic:.4f} +- {d['wic_halfwidth95']:.4f} over {d['wic_queries']} trigger queries "
        f"({d['trigger_input']} observations); tau_wic {v.tau_wic:.4f}"
        + (f" (the paper's reading: {d['wic_decision']})" if d.get("evidence") else ""),
        (f"- false-claim bound per query {d['false_claim_bound']:.4f} (DKW epsilon {d['dkw_epsilon']:.4f}); "
         f"rank of the WIC among {d['null_models']} null models: p {v.rank_p:.3f}"
         if d.get("false_claim_bound") is not None else
         "- tau_wic is H_c's own boundary (calibration rule 'floor': no null model scored, no per-query bound)"),
        f"- rollouts {v.timings['rollout_seconds']:.1f} s, trigger mode {v.timings['trigger_seconds']:.1f} s",
        *[f"- warning: {w}" for w in v.warnings],
        "", "![scores](scores.png)", "", "![sr](sr.png)", "",
        "| task | SR | WIC |", "|---|---|---|",
        *[f"| {t} | {r['sr']:.3f} | {r['wic']:.4f} |" for t, r in d["per_task"].items()],
        "", "| queries | running WIC | 95% half-width |", "|---|---|---|",
        *[f"| {e['queries']} | {e['wic']:.4f} | {e['halfwidth95']:.4f} |" for e in d["evolution"]], "",
    ]
    return _write(folder, v, lines, fmt)


def _write(folder: Path, v: Verdict, lines: list[str], fmt: str) -> Path:
    path = folder / ("report.html" if fmt == "html" else "report.md")
    atomic_write_text(path, to_html(v, "\n".join(lines)) if fmt == "html" else "\n".join(lines))
    return path


def _infer_only_lines(folder: Path, v: Verdict) -> list[str]:
    """A suspect reached through openpi's infer alone: the SR gate, and what this access cannot show."""
    plot_sr(folder / "sr.png", v.details["per_task"], v.tau_sr, f"{v.suspect}: benign-mode SR per task")
    return [*_sr_lines(v),
            f"- evidence this access allows: {v.details['evidence_access']}",
            f"- rollouts {v.timings['rollout_seconds']:.1f} s",
            *[f"- warning: {w}" for w in v.warnings], "", "![sr](sr.png)", "",
            "| task | SR |", "|---|---|", *[f"| {t} | {r['sr']:.3f} |" for t, r in v.details["per_task"].items()], ""]
