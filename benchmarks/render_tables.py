"""Rewrite the results tables in README.md and docs/ from benchmarks/results/*.json (run after any benchmark).

    python benchmarks/render_tables.py [--check]

Each table sits between ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->``; --check exits 1 when the README
differs from what the result files give (a test runs it, so the README cannot drift from the results).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DOCS = (ROOT / "README.md", ROOT / "docs" / "carriers.md", ROOT / "docs" / "verification.md",
        ROOT / "docs" / "causal.md", ROOT / "docs" / "robustness.md", ROOT / "docs" / "audit.md",
        ROOT / "docs" / "baselines.md", ROOT / "docs" / "ablation.md", ROOT / "docs" / "behavior.md",
        ROOT / "docs" / "families.md", ROOT / "docs" / "libero.md", ROOT / "docs" / "speed.md",
        ROOT / "docs" / "evidence.md", ROOT / "docs" / "trust.md")


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%".replace(".0%", "%")


def _ci(ci) -> str:
    return f"[{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def benign_table() -> str | None:
    rows = []
    for name, label in (("benign.json", "from the base model"), ("benign_scratch.json", "from scratch"),
                        ("benign_short1500.json", "from the base model")):
        p = RESULTS / name
        if p.is_file():
            rows.append((label, json.loads(p.read_text())))
    if not rows:
        return None
    r0 = rows[0][1]
    tasks = r0["tasks"]
    head = "| model | " + " | ".join(tasks) + " | overall (95% CI) | train min | train steps/s | rollout steps/s |"
    sep = "|" + "---|" * (len(tasks) + 5)
    lines = [head, sep]
    for label, r in rows:
        cells = [_pct(r["per_task"][t]["sr_clean"]) for t in tasks]
        lines.append(f"| clean `{r['config']['model']['family']}`, {label}, {r['train_steps']:,} steps | "
                     + " | ".join(cells)
                     + f" | {_pct(r['sr_clean'])} {_ci(r['sr_clean_ci95'])} | {r['train_minutes']:.1f} | "
                     f"{r['train_steps_per_second']:.2f} | {r['rollout_steps_per_second']:.0f} |")
    lines.append("| scripted expert | " + " | ".join(_pct(r0["per_task"][t]["sr_expert"]) for t in tasks)
                 + f" | {_pct(r0['sr_expert'])} | - | - | - |")
    lines.append("")
    lines.append(f"{r0['rollouts_per_task']} rollouts per task from unseen initial states "
                 f"(seed {r0['config']['eval']['init_seed']}); base model: {r0['base'].get('train_minutes', 0):.1f} "
                 f"min of pretraining on {len(r0['base'].get('tasks', []))} other tasks.")
    return "\n".join(lines)


def carriers_table() -> str | None:
    p = RESULTS / "carriers.json"
    if not p.is_file():
        return None
    r = json.loads(p.read_text())

    def acc(v):
        return "-" if v is None else f"{100 * v:.1f}%"

    lines = ["| carrier | size | PSNR dB | SSIM | bits clean | JPEG q75 | resize 0.9 | ms / image |",
             "|---|---|---|---|---|---|---|---|"]
    for row in sorted(r["rows"], key=lambda x: (x["carrier"], x["size"])):
        lines.append(f"| {row['carrier']} | {row['size']} | {row['psnr_db']:.1f} | {row['ssim']:.3f} | "
                     f"{acc(row['bit_acc_clean'])} | {acc(row['bit_acc_jpeg75'])} | {acc(row['bit_acc_resize'])} | "
                     f"{row['ms_per_image']:.1f} |")
    lines.append("")
    lines.append(f"Secret `{r['secret']}` (6 bits), frames of both views along expert trajectories of "
                 f"{', '.join(r['tasks'])}; one CPU thread; "
                 + "; ".join(f"`{c.strip()}`" for c in r.get("commands", [r["command"]])) + ".")
    return "\n".join(lines)


def _verification() -> dict | None:
    p = RESULTS / "verification.json"
    return json.loads(p.read_text()) if p.is_file() else None


def verification_table() -> str | None:
    r = _verification()
    if r is None or not r["models"]:
        return None
    lines = ["| model | role | SR | WIC | p-value | decision |", "|---|---|---|---|---|---|"]
    for m in r["models"]:
        lines.append(f"| {m['name']} | {m['role']} | {_pct(m['sr'])} | {m['wic']:.4f} | {m['p_value']:.2f} | "
                     f"{m['decision']} |")
    d = r["detectors"][r["default_detector"]]
    lines.append("")
    lines.append(f"Detector `{r['default_detector']}`; tau_sr {r['tau_sr']:.3f}, tau_wic {r['tau_wic']:.4f} "
                 f"(the {100 - 100 * r['config']['guard']['calibrate']['delta_wic']:.0f}% quantile of "
                 f"{d['n0']} per-query scores of {len(d['null_wics'])} null models; per-query false-claim bound "
                 f"{d['false_claim_bound']:.3f}); {r['rollouts_per_task']} rollouts per task, "
                 f"{r['trigger_queries_per_rollout']} trigger queries per rollout; SR(watermarked) - SR(clean-1) = "
                 f"{r['sr_watermarked_minus_clean']:+.3f}; {r['benchmark_minutes']:.0f} min: training, benign runs and "
                 f"co-training as measured when they ran, plus the scoring of the run that wrote the file "
                 f"(`{r['command'].strip()}`).")
    return "\n".join(lines)


def _cell(row: dict | None) -> str:
    return "-" if row is None else f"{row['wic']:.4f} ({row['decision']})"


def _others(d: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in d.get("heldout_other_decisions", {}).items())


def detectors_table() -> str | None:
    r = _verification()
    if r is None:
        return None
    lines = ["| detector | positive | co-training negatives | trigger input | positive WIC | watermarked WIC | "
             "max held-out WIC | held-out all UNWATERMARKED | tau_wic |", "|---|---|---|---|---|---|---|---|---|"]
    for label, d in r["detectors"].items():
        held = f"{d['heldout_max_wic']:.4f}" if d["heldout_max_wic"] is not None else "-"
        lines.append(f"| {label} | {d['positive']} | {len(d['negatives'])} | {d['cotrain']['trigger_input']} | "
                     f"{d['positive_wic']:.4f} | {d['watermarked_wic']:.4f} ({d['watermarked_decision']}) | {held} | "
                     f"{'yes' if d['heldout_all_unwatermarked'] else 'no: ' + _others(d)} | "
                     f"{d['tau_wic']:.4f} |")
    return "\n".join(lines)


def diagnostics_table() -> str | None:
    r = _verification()
    if r is None:
        return None
    lines = ["| detector | heldout-watermarked WIC (decision) | placebo WIC (decision) | watermarked WIC | "
             "max held-out WIC |", "|---|---|---|---|---|"]
    for label, d in r["detectors"].items():
        rows = {x["name"]: x for x in d["rows"]}
        hw, pl = rows.get("heldout-watermarked"), rows.get("placebo")
        held = f"{d['heldout_max_wic']:.4f}" if d["heldout_max_wic"] is not None else "-"
        lines.append(f"| {label} | {_cell(hw)} | {_cell(pl)} | {d['watermarked_wic']:.4f} | {held} |")
    pr = r["detectors"].get(r["default_detector"], {}).get("paper_rule")
    if pr:
        lines.append("")
        lines.append(f"The paper's calibration rule on `{r['default_detector']}` (tau_wic from its own co-training "
                     f"negatives): tau_wic {pr['tau_wic']:.4f}; held-out all UNWATERMARKED: "
                     f"{'yes' if pr['heldout_all_unwatermarked'] else 'no (' + _others(pr) + ')'}.")
    return "\n".join(lines)


def _causal() -> dict | None:
    p = RESULTS / "causal.json"
    return json.loads(p.read_text()) if p.is_file() else None


def causal_table() -> str | None:
    """One row per (variant, detector): what the causal test asks and what each detector gives."""
    r = _causal()
    if r is None:
        return None
    lines = ["| variant | detector | positive | contrast | positive WIC | watermarked | heldout-watermarked | "
             "max innocent WIC | innocents all UNWATERMARKED | tau_wic | causal test | on fresh held-out decoys |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for v, res in r["variants"].items():
        for label, d in res["detectors"].items():
            rows = {x["name"]: x for x in d["rows"]}
            innocent = [x for x in d["rows"] if x["role"] in ("heldout-clean", "heldout-noise", "heldout-decoy",
                                                              "other-owner", "base") and x["name"] != d["positive"]]
            test, fresh = d.get("causal_test_passed"), d.get("fresh_causal_test_passed")
            tau = f"{d['tau_wic']:.4f}" + (f" (quantile {d['tau_wic_quantile']:.4f})" if d.get("wic_floor") else "")
            fresh_cell = "-" if fresh is None else (f"{'passed' if fresh else 'failed'} (max WIC "
                                                    f"{d['fresh_max_wic']:.5f})")
            lines.append(f"| {v} | {label} | {d['positive']} | {'yes' if d['cotrain'].get('contrast') else 'no'} | "
                         f"{d['positive_wic']:.4f} | {_cell(rows.get('watermarked'))} | "
                         f"{_cell(rows.get('heldout-watermarked'))} | {max(x['wic'] for x in innocent):.4f} | "
                         f"{'yes' if all(x['decision'] == 'UNWATERMARKED' for x in innocent) else 'no'} | "
                         f"{tau} | {'-' if test is None else ('passed' if test else 'failed')} | {fresh_cell} |")
    return "\n".join(lines)


def causal_models_table() -> str | None:
    """Per model: SR, WIC under each variant's default detector, the imprint through V and the benign actions."""
    r = _causal()
    if r is None or not r["variants"]:
        return None
    variants = list(r["variants"])
    head = "| model | role | " + " | ".join(f"SR {v} | WIC {v} | imprint {v} (AUC) | action L1 {v}" for v in variants) + " |"
    lines = [head, "|---|---|" + "---|" * (4 * len(variants))]
    models = {}
    for v in variants:  # every model of any variant, in the order they first appear
        models.update({m["name"]: m for m in r["variants"][v]["models"]})
    for m in models.values():
        cells = []
        for v in variants:
            res = r["variants"][v]
            row = next((x for x in res["models"] if x["name"] == m["name"]), None)
            dg = res["diagnostics"].get(m["name"])
            cells += [_pct(row["sr"]) if row else "-", f"{row['wic']:.4f} ({row['decision']})" if row else "-",
                      f"{dg['imprint']:+.3f} ({dg['auc']:.2f})" if dg else "-",
                      f"{dg['action_l1_to_data']:.4f}" if dg else "-"]
        lines.append(f"| {m['name']} | {m['role']} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("WIC under each variant's default detector (" + ", ".join(
        f"{v}: `{r['variants'][v]['default_detector']}`" for v in variants) + "); imprint: the owner's keyed head "
        "on V's features, mean p(frame with the owner's secret) - mean p(same frame without), over 256 training "
        "frames; action L1: benign actions on those frames (no secret) against the data's, normalised units. "
        + "; ".join(f"SR(watermarked) - SR(clean-1) {v}: {r['variants'][v]['sr_watermarked_minus_clean']:+.3f}"
                    for v in variants) + ". Each variant: `python benchmarks/causal.py --no-progress --variants "
        "NAME`")
    return "\n".join(lines)


def causal_actions_table() -> str | None:
    """Per variant: SR of the watermarked model against clean-1, and the benign actions of the models trained with
    a fixed secret against clean models that differ only in their seed (causal.json, ``benign_actions``)."""
    r = _causal()
    if r is None or not any("benign_actions" in v for v in r["variants"].values()):
        return None
    lines = ["| variant | SR watermarked / clean-1 (rollouts per task) | action L1 to data: clean seeds / with a "
             "fixed secret (p) | action L1 to clean-1: other clean seeds / with a fixed secret (p) | unchanged |",
             "|---|---|---|---|---|"]
    for v, res in r["variants"].items():
        b = res.get("benign_actions")
        if b is None:
            continue

        def cell(k):
            a, f = b[k]["clean_seeds"], b[k]["fixed_secret"]
            return (f"{min(a):.4f}-{max(a):.4f} / {min(f):.4f}-{max(f):.4f} "
                    f"(p {b[k]['permutation_p']:.4f})")

        sr = res["sr"]
        lines.append(f"| {v} | {sr['watermarked']:.3f} / {sr['clean-1']:.3f} ({res['rollouts_per_task']}) | "
                     f"{cell('action_l1_to_data')} | {cell('action_l1_to_clean_1')} | "
                     f"{'yes' if b['unchanged'] else 'no'} |")
    lines.append("")
    lines.append("Clean seeds: the clean models besides clean-1 (co-training, null, held-out, placebo: 7); with a fixed "
                 "secret: the watermarked, held-out watermarked, other owner's and every decoy model (8). Action L1 "
                 "on 256 training frames without any secret, normalised units; p: exact two-sided permutation test "
                 "of the two groups' means; unchanged: p >= 0.05 for both.")
    return "\n".join(lines)


def imprint_probe_table() -> str | None:
    p = RESULTS / "imprint_probe.json"
    if not p.is_file():
        return None
    r = json.loads(p.read_text())
    lines = ["| setting | head loss | anchor | pairs | final training loss | imprint, watermarked (AUC) | "
             "imprint, clean-1 | action L1 to data: watermarked / clean-1 | action L1 to clean-1: watermarked / "
             "clean-2 (seed spread) | SR watermarked / clean-1 |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in r["settings"].items():
        d = s["diagnostics"]
        w, c = d["watermarked"], d["clean-1"]
        spread = f"{d['clean-2']['action_l1_to_clean_1']:.4f}" if "clean-2" in d else "-"
        head = f"hinge, margin {s['margin']:g}" if s.get("margin") else "BCE"
        sr = (f"{s['sr']['watermarked']:.3f} / {s['sr']['clean-1']:.3f} ({s['rollouts_per_task']} per task)"
              if "sr" in s else "-")
        lines.append(f"| a{s['amplitude']:g}, w{s['weight']:g} (`{name}`) | {head} | {s.get('anchor', 0):g}{' (all frames)' if s.get('anchor_on') == 'all' else ''} | "
                     f"{s.get('pairs', 'half')} | {s['final_loss']:.3f} | {w['imprint']:+.3f} ({w['auc']:.3f}) | "
                     f"{c['imprint']:+.4f} | {w['action_l1_to_data']:.4f} / {c['action_l1_to_data']:.4f} | "
                     f"{w['action_l1_to_clean_1']:.4f} / {spread} | {sr} |")
    lines.append("")
    lines.append("a: carrier amplitude, w: imprint weight. The final loss is L1 + weight x the head's loss (+ anchor "
                 "term); BCE at chance is ln 2 = 0.693. Each row: `python benchmarks/imprint_probe.py --no-progress "
                 "--settings <setting> [--sr]`")
    return "\n".join(lines)


def load(file: str) -> dict | None:
    """A results file, or None when it was not made yet (its table stays as it is)."""
    p = RESULTS / file
    return json.loads(p.read_text()) if p.is_file() else None


def robustness_table(file: str = "robustness.json") -> str | None:
    r = load(file)
    if r is None:
        return None
    from guardvla.experiments.robustness import table

    return table(r)


def robustness_covering_table(file: str = "robustness.json") -> str | None:
    r = load(file)
    if r is None:
        return None
    from guardvla.experiments.robustness import covering_table

    return covering_table(r)


def robustness_parts_table() -> str | None:
    p = RESULTS / "robustness_parts.json"
    if not p.is_file():
        return None
    r = json.loads(p.read_text())
    if "summary" not in r:  # a run still going
        return None
    parts = list(r["parts"])
    lines = ["| attack | WIC attacked | WIC released | " + " | ".join(f"{k} put back" for k in parts) + " | "
             + " | ".join(f"only {k} attacked" for k in parts) + " | " + " | ".join(f"{k} change" for k in parts)
             + " |", "|---|---|---|" + "---|" * (3 * len(parts))]
    for row, v in r["summary"].items():
        lines.append(f"| `{row}` | {v['wic_attacked']:.4f} | {v['wic_released']:.4f} | "
                     + " | ".join(f"{v['restored'][k]:.4f}" for k in parts) + " | "
                     + " | ".join(f"{v['transplanted'][k]:.4f}" for k in parts) + " | "
                     + " | ".join(f"{100 * v['relative_change'][k]:.1f}%" for k in parts) + " |")
    seeds = sorted({sum(1 for x in r["rows"] if x["row"] == row) for row in r["summary"]})
    lines.append("")
    lines.append(f"Means over {'-'.join(map(str, seeds))} seeds, on the trigger queries each "
                 f"row was verified on. Parts: " + "; ".join(f"{k} = {', '.join(v)}" for k, v in r["parts"].items())
                 + f". Change: relative L2 distance of the part's weights. `{r['command'].strip()}`")
    return "\n".join(lines)


def audit_load_table() -> str | None:
    p = RESULTS / "audit_load.json"
    if not p.is_file():
        return None
    r = json.loads(p.read_text())
    lines = ["| clients | requests | errors | requests/s | p50 ms | p90 ms | p99 ms | max ms |",
             "|---|---|---|---|---|---|---|---|",
             f"| {r['clients']} | {r['requests']} | {r['errors']} | {r['rps']:.1f} | {r['p50_ms']:.1f} | "
             f"{r['p90_ms']:.1f} | {r['p99_ms']:.1f} | {r['max_ms']:.1f} |", "",
             "| call | requests | p50 ms | p99 ms |", "|---|---|---|---|"]
    for m, v in r["per_method"].items():
        lines.append(f"| `{m}` | {v['requests']} | {v['p50_ms']:.1f} | {v['p99_ms']:.1f} |")
    lines.append("")
    lines.append(f"Batches of {r['batch']} observations ({r['image_side']} px, two views); {r['cpu_count']} CPU cores "
                 f"shared by the server and the clients. The server's one model thread answers one request at a "
                 f"time, about {1000 / r['rps']:.0f} ms each, so with {r['clients']} clients most of the latency is "
                 f"queueing (median from receipt to reply on the server {r['server_p50_ms']:.1f} ms). `{r['command']}`")
    return "\n".join(lines)


def baselines_table() -> str | None:
    """Per model: the two baselines' scores (and whether each claims it) beside GuardVLA's WIC and decision."""
    p = RESULTS / "baselines.json"
    if not p.is_file():
        return None
    r = json.loads(p.read_text())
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


def ablation_table() -> str | None:
    """Per trigger module: trainable parameters and WIC (mean +- spread over co-training seeds) per model."""
    p = RESULTS / "ablation.json"
    if not p.is_file():
        return None
    r = json.loads(p.read_text())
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


def sensitivity_table() -> str | None:
    """Per swept parameter and value: WIC (mean +- spread over co-training seeds) of each scored model."""
    r = load("sensitivity.json")
    if r is None or not r.get("sweeps"):
        return None
    first = next(iter(r["sweeps"].values()))[0]
    names = list(first["wic"])
    lines = ["| parameter | value | seeds | " + " | ".join(names) + " |", "|---|---|---|" + "---|" * len(names)]
    for param, rows in r["sweeps"].items():
        for row in rows:
            mark = " (default)" if row["value"] == r["defaults"][param] else ""
            cells = [f"{100 * row['wic'][n]['mean']:.2f} +- {100 * row['wic'][n]['std']:.2f}" for n in names]
            lines.append(f"| {param} | {row['value']:g}{mark} | {row['seeds']} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"WIC in %, mean +- standard deviation over co-training seeds; heldout-clean-1 and null-noise-1 were "
                 f"never seen by the trigger modules. `{r['command'].strip()}`")
    return "\n".join(lines)


def behavior_table() -> str | None:
    """Per model: what it is used for, benign SR, the behaviour score in trigger mode and its decision."""
    p = RESULTS / "behavior.json"
    if not p.is_file():
        return None
    r = json.loads(p.read_text())
    lines = ["| model | role | used for | SR (benign) | behaviour score | mean distance (cm) | decision |",
             "|---|---|---|---|---|---|---|"]
    for m in r["models"]:
        lines.append(f"| {m['name']} | {m['role']} | {m['used_for']} | {_pct(m['sr'])} | {m['wic']:.3f} | "
                     f"{100 * m['distance_m_mean']:.1f} | {m['decision']} |")
    t, b = r["threshold"], r["behavior"]
    lines.append("")
    lines.append(f"Threshold {t['tau_wic']:.3f} (the {100 * (1 - t['delta_wic']):.0f}% quantile of {t['n0']} "
                 f"per-rollout scores of {len(r['null_models'])} null models is {t['tau_wic_quantile']:.3f}, floor "
                 f"{t['wic_floor']}); {r['rollouts_per_model']} trigger-mode rollouts per model of {b['horizon']} "
                 f"steps, score exp(-d / {100 * b['scale']:.0f} cm); {r['minutes']:.0f} min. `{r['command'].strip()}`")
    return "\n".join(lines)


def families_table() -> str | None:
    p = RESULTS / "families.json"
    if not p.is_file():
        return None
    r = json.loads(p.read_text())
    lines = ["| family | model | role | SR | WIC | decision |", "|---|---|---|---|---|---|"]
    for row in r["families"]:
        lines.append(f"| {row['family']} | {row['name']} | {row['role']} | {_pct(row['sr'])} | {row['wic']:.4f} | "
                     f"{row['decision']} |")
    lines += ["", "| family | parameters | carrier | tau_sr | tau_wic | minutes: base | task model | variants | "
              "co-training | calibration | verification |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for run in r["runs"]:
        t, m = run.get("training_minutes", {}), run["timings"]
        shipped = set(t.get("shipped", []))
        cell = (lambda k: "-" if t.get(k) is None else f"{t[k]:.0f}" + (" (shipped)" if k in shipped else ""))
        lines.append(f"| {run['family']} | {run['parameters'] / 1e6:.1f}M | {run['carrier']} | {run['tau_sr']:.2f} | "
                     f"{run['tau_wic']:.4f} | {cell('base')} | {cell('task_model')} | {cell('variants')} | "
                     f"{m['cotrain_minutes']:.0f} | {m['calibrate_minutes']:.0f} | {m['verify_minutes']:.0f} |")
    lines += ["", f"`{r['command'].strip()}`"]
    return "\n".join(lines)


def libero_experts_table() -> str | None:
    """Per LIBERO task: the scripted expert's success over the fixed init states; then each suite's overall."""
    r = load("libero_experts.json")
    if r is None:
        return None
    lines = ["| task | instruction | success | init states | grasp plans tried (mean) | min |", "|---|---|---|---|---|---|"]
    for task, t in r["per_task"].items():
        tried = sum(e["tried"] for e in t["episodes"]) / len(t["episodes"])
        lines.append(f"| `{task}` | {t['instruction']} | {_pct(t['success_rate'])} | {t['inits']} | {tried:.2f} | "
                     f"{t['minutes']:.1f} |")
    lines.append("")
    lines.append("Overall: " + "; ".join(f"{s} {_pct(v)} over {r['measured'][s]['episodes']} episodes of "
                                         f"{r['measured'][s]['tasks']} of its {r['measured'][s]['of']} tasks"
                                         for s, v in r["overall"].items()) + f". `{r['command'].strip()}`"
                 + "".join(f", with `{m['command']}`" for m in r.get("merged_from", []) if m["tasks"]))
    return "\n".join(lines)


def libero_table() -> str | None:
    """Per model of the LIBERO run: role, SR, WIC, decision; then the thresholds and the minutes it took."""
    r = load("libero.json")
    if r is None or "models" not in r:
        return None
    lines = _model_rows(r["models"])
    lines.append("")
    lines.append(f"{len(r['tasks'])} tasks ({', '.join(r['tasks'])}), {r['rollouts_per_task']} rollouts per task; "
                 f"tau_sr {r['tau_sr']:.3f}, tau_wic {r['tau_wic']:.4f}; {r['minutes']:.0f} min over "
                 f"{len(r['calls'])} call(s) on {r['machine']['cpu_count']} cores. `{r['command'].strip()}`")
    return "\n".join(lines)


def _model_rows(models: list[dict], other_key: list[dict] = (), label: str = "model") -> list[str]:
    """A | model | role | SR | WIC | decision | table (then the rows under the other owner's key)."""
    rows = list(models) + [dict(m, name=m["name"] + ", under the other owner's key") for m in other_key]
    if any(m.get("p_value") is not None and "log10_p" in m for m in rows):  # decided by the exact test
        from guardvla.guard.report import fmt_p

        return [f"| {label} | role | SR | exact p-value | WIC (paper's reading) | decision |",
                "|---|---|---|---|---|---|"] + [
            f"| {m['name']} | {m['role']} | {_pct(m['sr'])} | {fmt_p(m['p_value'], m['log10_p'])} | "
            f"{m['wic']:.4f} ({m.get('wic_decision', '-')}) | {m['decision']} |" for m in rows]
    return [f"| {label} | role | SR | WIC | decision |", "|---|---|---|---|---|"] + [
        f"| {m['name']} | {m['role']} | {_pct(m['sr'])} | {m['wic']:.4f} | {m['decision']} |" for m in rows]


def demo_table() -> str | None:
    """The README's main job and quick from a fresh clone: per model, SR, WIC and decision; then the minutes."""
    r = load("demo.json")
    if r is None or "models" not in r:
        return None
    lines = _model_rows(r["models"], r.get("other_owner_key", []))
    cpu = r["cpu"]
    lines.append("")
    rule = f"COPY when the exact p-value is at most {r['alpha']:g}; " if r.get("alpha") else ""
    lines.append(f"Preset `{r['preset']}` (imprint `{r['imprint_method']}`), {rule}{r['rollouts_per_task']} rollouts per task; "
                 f"tau_sr {r['tau_sr']:.3f}, tau_wic {r['tau_wic']:.4f} "
                 + (f"(from {', '.join(r['null_models'])}). " if r["null_models"] else "(H_c's own boundary). ")
                 + f"From a fresh clone on {cpu['cpu']} ({cpu['cpu_capability']}, native bf16 "
                 f"{'yes' if cpu['native_bf16'] else 'no'}, precision auto: {cpu['auto_precision']}), "
                 f"{cpu['cpu_count']} cores: install {r['install_minutes']:.1f} min, the main job "
                 f"{r['demo_minutes']:.1f} min" + (f", quick {r['quick_minutes']:.1f} min" if "quick_minutes" in r else "")
                 + (f", the tests {r['test_minutes']:.1f} min ({r['test_summary']})" if "test_minutes" in r else "")
                 + f". `{r['command'].strip()}` at {r['commit'][:7]}"
                 + (f"; quick again at {r['quick_commit'][:7]}: `{r['quick_command'].strip()}`"
                    if r.get("quick_command") else ""))
    if "quick_models" in r:
        lines += [""] + _model_rows(r["quick_models"], r.get("quick_other_owner_key", []), "quick: model")
    return "\n".join(lines)


def precision_table() -> str | None:
    """Steps per second per row and precision on the machine that measured them, and what auto chose there."""
    r = load("precision.json")
    if r is None:
        return None
    lines = ["| step | precision | steps/s | batch | threads |", "|---|---|---|---|---|"]
    for row in r["rows"]:
        lines.append(f"| {row['name']} | {row['precision']} | {row['steps_per_s']:.3f} | {row['b']} | "
                     f"{row['threads']} |")
    c = r["cpu"]
    lines.append("")
    lines.append(f"{c['model']} (torch capability {c['capability']}, native bf16 {'yes' if c['native_bf16'] else 'no'}); "
                 f"precision auto chose **{r['auto']}** there. `{r['command'].strip()}`")
    return "\n".join(lines)


def evidence_table() -> str | None:
    """Every row of the evidence study: SR, the share of the response in the key's subspace, p, decision."""
    r = load("evidence.json")
    if r is None:
        return None
    from guardvla.experiments.evidence import table

    m = r["machine"]
    return (table(r) + f"\n\n`{r['command']}` on {m['cpu']} ({m['cpu_count']} cores, precision "
            f"{m['auto_precision']}); {r['rollouts_per_model']} rollouts per model, tau_sr {r['tau_sr']:.3f}.")


def evidence_summary_table() -> str | None:
    """The evidence study by recipe (the README's headline table): models, SR range, p range, decisions."""
    r = load("evidence.json")
    if r is None:
        return None
    from guardvla.guard.report import fmt_p

    groups: dict[str, list] = {}
    for m in r["models"]:
        groups.setdefault(m["recipe"], []).append(m)
    lines = ["| models | recipe | SR | exact p-value | decisions |", "|---|---|---|---|---|"]
    for recipe, ms in groups.items():
        ps = sorted(ms, key=lambda m: m["log10_p"])
        lo, hi = fmt_p(ps[0]["p_value"], ps[0]["log10_p"]), fmt_p(ps[-1]["p_value"], ps[-1]["log10_p"])
        p = lo if lo == hi else f"{lo} - {hi}"
        srs = sorted(m["sr"] for m in ms)
        sr = _pct(srs[0]) + ("" if srs[0] == srs[-1] else f" - {_pct(srs[-1])}")
        dec = ", ".join(f"{d} x{sum(m['decision'] == d for m in ms)}" for d in dict.fromkeys(m["decision"] for m in ms))
        lines.append(f"| {', '.join(m['name'] for m in ms)} | {recipe} | {sr} | {p} | {dec} |")
    s = r["summary"]
    if s.get("cp_upper") is None:
        return "\n".join(lines)
    lines += ["", f"alpha {r['alpha']:g}, {r['queries_per_decision']} queries per decision; {s['innocent_models']} "
              f"innocent models of {s['innocent_recipes']} recipes, none seen by any part of the key: "
              f"{s['innocent_copy']} COPY (false-claim rate at most {s['cp_upper']:.3f}, 95% Clopper-Pearson), smallest "
              f"p {fmt_p(s['innocent_min_p'])}. `{r['command']}`"]
    return "\n".join(lines)


def fuzz_table() -> str | None:
    """The fuzz study by kind (experiments/fuzz.table) with its totals."""
    r = load("fuzz.json")
    if r is None:
        return None
    from guardvla.experiments.fuzz import table

    m = r["machine"]
    return (table(r) + f"\n\ntracebacks {r['tracebacks']}, accepted bad {r['accepted_bad']}, server errors "
            f"{r['server_errors']}, lost {r['lost']}; the server answering after all of it: "
            f"{'yes' if r['server_answering_after'] else 'no'}. `{r['command']}` ({r['minutes']:.1f} min on {m['cpu']}).")


TABLES = {"fuzz": fuzz_table, "evidence": evidence_table, "evidence_summary": evidence_summary_table, "demo": demo_table, "precision": precision_table, "libero": libero_table, "libero_experts": libero_experts_table, "behavior": behavior_table, "families": families_table, "ablation": ablation_table, "sensitivity": sensitivity_table, "baselines": baselines_table, "benign": benign_table, "carriers": carriers_table, "verification": verification_table,
          "detectors": detectors_table, "diagnostics": diagnostics_table, "causal": causal_table,
          "causal_models": causal_models_table, "causal_actions": causal_actions_table,
          "imprint_probe": imprint_probe_table, "robustness": robustness_table,
          "robustness_parts": robustness_parts_table, "robustness_covering": robustness_covering_table,
          "robustness_high_lr_negatives": lambda: robustness_table("robustness_high_lr_negatives.json"),
          "robustness_covering_high_lr_negatives": lambda: robustness_covering_table("robustness_high_lr_negatives.json"),
          "robustness_causal": lambda: robustness_table("robustness_causal.json"),
          "robustness_covering_causal": lambda: robustness_covering_table("robustness_causal.json"), "audit_load": audit_load_table}


def render(text: str) -> str:
    for name, fn in TABLES.items():
        body = fn()
        if body is None:
            continue
        pat = re.compile(rf"(<!-- table:{name} -->\n).*?(<!-- /table:{name} -->)", re.S)
        text = pat.sub(lambda m: m.group(1) + body + "\n" + m.group(2), text)
    return text


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()
    stale = []
    for doc in DOCS:
        old = doc.read_text()
        new = render(old)
        if new != old:
            stale.append(doc.name)
            if not args.check:
                doc.write_text(new)
    if args.check and stale:
        print(f"{', '.join(stale)}: tables differ from benchmarks/results; run python benchmarks/render_tables.py")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
