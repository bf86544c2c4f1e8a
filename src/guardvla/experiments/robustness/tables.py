"""The robustness report's tables and the prose numbers docs/ quote."""

from __future__ import annotations

import re

from guardvla.experiments.robustness.rows import ROWS
from guardvla.guard.report import fmt_p
from guardvla.guard.verdict import COPY


# --- tables -------------------------------------------------------------------------------------------------
def table(r: dict) -> str:
    """The report as a Markdown table: a row per attack (SR, the weakest seed's exact p, WIC, decision), with
    false claims, lost watermarks and rows whose control is a COPY marked, and the run's thresholds under it."""
    has_p = any(a.get("log10_p") is not None for a in r["attacks"])
    lines = ["| attack | what it does | SR (std) | SR >= tau_sr | " + ("exact p (weakest seed) | " if has_p else "")
             + "WIC (std) | decision | seeds |", "|---|---|---|---|---|---|---|" + ("---|" if has_p else "")]
    # a control (an innocent model through a row's attack, verified the same way) that is called a COPY makes
    # the attacked row's COPY no evidence
    false_controls = {a["control_of"]: a["name"] for a in r["attacks"]
                      if a.get("control_of") and COPY in a.get("decisions", [])}
    for a in r["attacks"]:
        if "skipped" in a:
            lines.append(f"| `{a['name']}` | {a['what']} | - | - | " + ("- | " if has_p else "")
                         + f"- | not run: {a['skipped']} | - |")
            continue
        where = "; verified on the base suite (the attacker's)" if a.get("verified_on") == "base suite" else ""
        if where and a.get("tau_wic") is not None and a["tau_wic"] != r["tau_wic"]:
            where += f", tau_wic {a['tau_wic']:.4f} calibrated there (tau_sr {a['tau_sr']:.3f} for its rollouts)"
        if a.get("key_variant"):
            kv = a["key_variant"]
            where += f"; under the key `{kv['label']}` ({kv.get('about') or ', '.join(kv['overrides'])})"
        if a.get("null_attack"):
            where += (f"; tau_wic {a['tau_wic']:.4f} from the null models put through the same attack (with the "
                      f"two-view nulls' {r['tau_wic']:.4f}: {a['decision_suite_thresholds']})")
        innocent = a["source"] != "watermarked"
        decision, ds = a["decision"], a.get("decisions", [a["decision"]])
        if innocent and COPY in ds:
            decision = f"**{decision}: false claim**"
        elif a["sr_ok"] and not innocent and ds.count(COPY) < len(ds):
            lost = "" if COPY not in ds else f" in {len(ds) - ds.count(COPY)} of {len(ds)} seeds"
            decision = f"**{decision}: watermark lost{lost}**"
        if not innocent and COPY in ds and a["name"] in false_controls:
            decision = f"{decision}, **no evidence: its control `{false_controls[a['name']]}` is a COPY too**"
        pcol = ""
        if has_p:
            pcol = (fmt_p(a["p_value"], a["log10_p"]) if a.get("log10_p") is not None else "-") + " | "
        lines.append(f"| `{a['name']}` | {a['what']}{where} | {a['sr']:.3f} ({a['sr_std']:.3f}) | "
                     f"{'yes' if a['sr_ok'] else '**no**'} | {pcol}{a['wic']:.4f} ({a['wic_std']:.4f}) | {decision} | "
                     f"{len(a['seeds'])} |")
    tau_sr = next((a["tau_sr"] for a in r["attacks"] if "tau_sr" in a), float("nan"))
    lines.append("")
    under = f"; every row under the key `{r['main_key_variant']['label']}` ({r['main_key_variant']['about']})" \
        if r.get("main_key_variant") else ""
    lines.append(f"Run `{r['run']}`, {r['rollouts_per_task']} rollouts per task and seed on {len(r['tasks'])} "
                 f"tasks; tau_sr {tau_sr:.3f}, tau_wic {r['tau_wic']:.4f}{under}. `{r['command']}`"
                 + keys_note(r))
    return "\n".join(lines)


def values(r: dict) -> dict[str, str]:
    """The numbers prose quotes from a report: ``<row>.sr``, ``<row>.wic``, ``<row>.p`` (two significant digits) and
    ``<row>.decision`` of every measured row, and ``tau_sr`` (the unattacked row's: the protected suite's)."""
    out = {}
    for a in r["attacks"]:
        if "skipped" in a:
            continue
        out.update({f"{a['name']}.sr": f"{a['sr']:.2f}", f"{a['name']}.wic": f"{a['wic']:.2g}",
                    f"{a['name']}.decision": a["decision"]})
        if a.get("log10_p") is not None:
            out[f"{a['name']}.p"] = f"1e{a['log10_p']:.0f}" if a["p_value"] == 0 else f"{a['p_value']:.2g}"
        if a["name"] == "none":  # the protected suite's gate (rows verified on the base suite have their own)
            out["tau_sr"] = f"{a['tau_sr']:.3f}"
    return out


def every_row(command: str) -> str:
    """A call's command without its ``--rows`` choice: the one that measures (or keeps) every row."""
    return re.sub(r" --rows \S+", "", command)


def summary_table(r: dict) -> str:
    """One line per kind of attack: each variant's decision by the exact p-value on the released model (with its
    SR), and the decisions on innocent models (ones the key never saw) put through the same attacks."""
    kinds: dict[str, list[str]] = {}
    controls: dict[str, list[str]] = {}
    for a in r["attacks"]:
        if "skipped" in a or a.get("log10_p") is None or a.get("same_models") or a["name"] == "clean-reference":
            continue
        kind = a.get("attack") or "none"
        label = a["name"].removeprefix(kind).strip("-") or kind
        if a.get("key_variant"):
            continue  # measured under another key: in docs/robustness.md
        label = "unattacked" if kind == "none" else label.replace("-clean", "") if a["source"] != "watermarked" else label
        cell = f"{label} {a['decision']} (SR {a['sr']:.2f})"
        (controls if a["source"] != "watermarked" else kinds).setdefault(kind, []).append(cell)
    lines = ["| attack | on the released model: decision (SR) | on an innocent model, the same attack |",
             "|---|---|---|"]
    for kind, cells in kinds.items():
        lines.append(f"| {kind} | {'; '.join(cells)} | {'; '.join(controls.get(kind, [])) or '-'} |")
    seeds = max((len(a.get("seeds", [])) for a in r["attacks"]), default=0)
    missing = [n for n in ROWS if n not in {a["name"] for a in r["attacks"]} and ROWS[n].key is None]
    lines.append("")
    lines.append(f"Run `{r['run']}`, {seeds} seed per row; COPY when SR >= tau_sr and p <= alpha, CRASHED when "
                 f"SR < tau_sr; every row with its p-value in docs/robustness.md. `{every_row(r['command'])}` (rows "
                 f"kept across calls)" + (f". Not measured yet: {', '.join(missing)}" if missing else ""))
    return "\n".join(lines)


def keys_note(r: dict, covering: bool = False) -> str:
    """Which rows were measured under which key, when a report holds rows of several trainings of its recipe
    (the study keeps rows across machines whose CPUs train the same recipe into keys not bitwise the same)."""
    by_key: dict[str, list[str]] = {}
    for a in r["attacks"]:
        if "measured_under" in a and (not covering or "covering" in a):
            by_key.setdefault(a["measured_under"]["key_digest"], []).append(a["name"])
    if len(by_key) < 2:
        return ""
    keys = r.get("keys", {})

    def about(d: str) -> str:
        k = keys.get(d, {})
        what = [f"tau_wic {k['tau_wic']:.4f}"] if "tau_wic" in k else []
        if covering:
            what += [f"covering `{c}` tau_wic {v['tau_wic']:.5f}" for c, v in k.get("covering", {}).items()]
        m = k.get("machine", {})
        if m.get("cpu"):
            extra = ", ".join(str(m[f]) for f in ("cpu_capability", "auto_precision") if m.get(f))
            what.append(f"trained on {m['cpu']}" + (f" ({extra})" if extra else ""))
        return f"key `{d}` ({', '.join(what) or 'no record'}): " + ", ".join(f"`{n}`" for n in by_key[d])

    return (f" Rows measured under {len(by_key)} keys, each an own training of this recipe on another machine "
            "(CPUs that compute floats differently train it into keys that are not bitwise the same; a row and "
            "its control always share one): " + "; ".join(about(d) for d in by_key) + ".")


def covering_table(r: dict) -> str | None:
    """Each row's decision under the main thresholds and under each covering key (COVER); None without them."""
    cover = r.get("covering") or {}
    rows = [a for a in r["attacks"] if "covering" in a]
    if not cover or not rows:
        return None
    labels = list(cover)
    lines = ["| attack | source | WIC (std) | decision, main tau_wic " + f"{r['tau_wic']:.4f} | "
             + " | ".join(f"decision, covering `{k}` (tau_wic {max(cover[k]['tau_wic'], r['tau_wic']):.5f})"
                          for k in labels) + " |", "|---|---|---|---|" + "---|" * len(labels)]
    for a in rows:
        lines.append(f"| `{a['name']}` | {a['source']} | {a['wic']:.4f} ({a['wic_std']:.4f}) | {a['decision']} | "
                     + " | ".join(a["covering"].get(k, "-") for k in labels) + " |")
    lines.append("")
    lines.append("Covering null models: " + "; ".join(
        f"`{k}`: {v['null_attack']['kind']} {' '.join(v['null_attack']['options'])}, WICs "
        + ", ".join(f"{m} {w:.3f}" for m, w in v["null_wics"].items()) + f", tau_wic {v['tau_wic']:.5f}"
        for k, v in cover.items()) + f". `{r['command']}`" + keys_note(r, covering=True))
    return "\n".join(lines)
