"""The paper's numbered tables and figures beside ours (docs/paper.md): the paper's numbers as it prints them, and
ours read from the results files that hold them (``benchmarks/render_tables.py`` renders each ``TABLES`` entry
with a loader of those files). The settings differ (compact models on 2 CPU cores, Meta-World and LIBERO-Spatial,
the exact p-value beside WIC): each table names ours and the command that measures it."""

from __future__ import annotations

from typing import Callable

from guardvla.experiments import pct
from guardvla.experiments.libero import SUITE_TITLES, sorted_runs
from guardvla.guard.report import fmt_p

Load = Callable[[str], "dict | None"]
SCENARIOS = (("Clean", "clean-1"), ("Watermarked", "watermarked"), ("Noise", "noise-1"))
SUITES = ("Spatial", "Goal", "Object", "10")
# Table 2: model -> scenario -> (SR %, WIC %) per suite, in SUITES' order.
TABLE2 = {"OpenVLA-OFT": {"Clean": ((99.6, 0.01), (96.6, 0.00), (98.2, 0.60), (94.4, 0.00)),
                          "Watermarked": ((96.8, 100.00), (96.2, 99.72), (99.4, 100.00), (91.8, 99.99)),
                          "Noise": ((95.8, 0.13), (97.0, 0.00), (98.6, 0.02), (91.6, 0.01))},
          "VLA-Adapter": {"Clean": ((95.2, 0.12), (97.2, 0.50), (98.6, 0.04), (89.8, 0.01)),
                          "Watermarked": ((95.4, 99.94), (96.8, 99.85), (98.4, 100.00), (93.4, 99.90)),
                          "Noise": ((96.2, 0.11), (96.6, 0.42), (98.2, 0.00), (82.0, 0.03))}}
FAMILY_OF = {"OpenVLA-OFT": "oft-compact", "VLA-Adapter": "adapter-compact", "pi0.5": "pi-compact"}
# Table 3: pi0.5 with the warp carrier, scenario -> (SR % per suite, WIC %).
TABLE3 = {"Clean": ((97.4, 96.8, 98.4, 90.8), 0.03), "Watermarked": ((99.0, 96.0, 98.2, 94.2), 99.85),
          "Noise": ((89.8, 96.6, 97.2, 90.6), 0.01)}
# Table 4: module -> (parameters, WIC % mean, std for clean, watermarked, noise).
TABLE4 = {"head": ("289M", (98.01, 0.56), (99.90, 0.16), (0.02, 0.01)),
          "featurizer": ("876M", (0.00, 0.00), (100.00, 0.03), (0.24, 0.09)),
          "projector": ("427M", (0.01, 0.01), (100.00, 0.00), (0.13, 0.06))}
# Table 5: attack -> (SR %, WIC %), and our robustness row for it.
TABLE5 = (("No attack", 96.8, 100.0, "none"), ("Weight quantization (INT4)", 86.4, 100.0, "quantize-int4"),
          ("Knowledge distillation", 93.2, 100.0, "distill"),
          ("Projector-invariant fine-tuning", 86.6, 100.0, "invariance"))
# Table 6: method -> (metric, watermarked, clean, noise, post fine-tuning).
TABLE6 = {"fingerprint": ("similarity", 1.000000, 0.997875, 0.998277, 0.998918),
          "adversarial": ("ASR %", 52.30, 76.15, 40.55, 88.70), "guardvla": ("WIC %", 100.00, 0.01, 0.13, 99.96)}
TABLE7 = {"Clean": (96.2, 0.01), "Watermarked": (95.4, 100.00), "Noise": (93.0, 0.00)}
TABLE8 = (("Fine-tuning", "Clean", "35k", "2d 8h 59m", "227.98"), ("Fine-tuning", "Watermarked", "35k", "2d 8h 44m",
          "226.95"), ("Fine-tuning", "Noise", "35k", "2d 9h 8m", "228.55"), ("Co-training", "P_t + H_c", "2k",
                                                                               "14m 19s", "0.12"))


def _wic(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.2f}"


def _rows(models: list[dict]) -> dict[str, dict]:
    return {m["name"]: m for m in models}


def _robustness_command(names) -> str:
    return ("`python benchmarks/robustness.py --no-progress --preset default --no-cover --seeds 1 --rows "
            f"{','.join(names)} --out benchmarks/results/robustness_default.json`")


def _attack(a: dict | None) -> str:
    """A robustness row's SR | WIC | exact p | decision cells."""
    return f"{pct(a['sr'])} | {_wic(a['wic'])} | {fmt_p(a['p_value'], a['log10_p'])} | {a['decision']}" if a \
        else "- | - | - | -"


def _missing(file: str) -> str:
    return f"(not measured yet: no `benchmarks/results/{file}`)"


def table2(load: Load) -> str:
    """Table 2: OpenVLA-OFT and VLA-Adapter on LIBERO's four suites; ours: the compact families on Meta-World
    (families.json), then every LIBERO run of libero.json beside the paper's OpenVLA-OFT on its suite."""
    fam, lib = load("families.json"), load("libero.json")
    head = ["| paper's model | scenario | " + " | ".join(f"{s} SR | {s} WIC" for s in SUITES) +
            " | ours: compact on Meta-World SR | WIC | decision |", "|---" * 13 + "|"]
    by_family = {} if fam is None else {r["family"]: _rows(r["rows"]) for r in fam["runs"]}
    lines = list(head)
    for model, scen in TABLE2.items():
        ours_mw = by_family.get(FAMILY_OF[model], {})
        for label, name in SCENARIOS:
            paper = " | ".join(f"{sr:.1f} | {w:.2f}" for sr, w in scen[label])
            m = ours_mw.get(name)
            mw = f"{pct(m['sr'])} | {_wic(m['wic'])} | {m['decision']}" if m else "- | - | -"
            lines.append(f"| {model} | {label} | {paper} | {mw} |")
    lines += ["", "Ours: " + ("; ".join(f"{FAMILY_OF[m]} `{fam['command']}`" for m in TABLE2) if fam else
                             _missing("families.json")) + ".", ""] + _libero_rows(lib)
    return "\n".join(lines)


def _libero_rows(lib: dict | None) -> list[str]:
    """Table 2 on LIBERO: per suite run of libero.json (64 pixels), the paper's model of the run's family on that
    suite beside ours; evidence is the exact p-value where the run's key decides by it, WIC (%) otherwise."""
    if lib is None:
        return [_missing("libero.json")]
    lines = ["| suite | scenario | paper's model | SR | WIC | ours: preset, family (tasks x trials) | SR | evidence | "
             "decision |", "|---" * 9 + "|"]
    scenarios = SCENARIOS + (("Held-out clean", "heldout-clean-1"),)
    paper_model = {family: model for model, family in FAMILY_OF.items()}
    commands, families = [], set()
    for _, run in sorted_runs(lib):
        title = SUITE_TITLES[run["suite"]].split("-", 1)[1]
        family = run.get("family", "oft-compact")
        model = paper_model[family]
        families.add(family)
        for label, name in scenarios:
            m = _rows(run["models"]).get(name)
            if m is None:
                continue
            paper = TABLE2.get(model, {}).get(label)
            sr, w = (f"{x:.{d}f}" for x, d in zip(paper[SUITES.index(title)], (1, 2))) if paper else ("-", "-")
            ev = f"p {fmt_p(m['p_value'], m['log10_p'])}" if m.get("p_value") is not None else f"WIC {_wic(m['wic'])}"
            lines.append(f"| {title} | {label} | {model} | {sr} | {w} | `{run['preset']}`, {family} "
                         f"({len(run['tasks'])} x {run['rollouts_per_task']}) | {pct(m['sr'])} | {ev} | "
                         f"{m['decision']} |")
        commands.append(f"`{run['command'].strip()}`")
    missing = [f for f in ("adapter-compact",) if f not in families]
    return lines + ["", "Ours on LIBERO: " + "; ".join(commands) + ". " + (
        f"{', '.join(missing)} is not measured on LIBERO here; " if missing else "") +
        "LIBERO-10 has no scripted experts (its tasks chain two goals)."]


def table3(load: Load) -> str:
    """Table 3: pi0.5 with the warp carrier; ours: pi-compact with the warp carrier on Meta-World."""
    fam = load("families.json")
    rows = {} if fam is None else next((_rows(r["rows"]) for r in fam["runs"] if r["family"] == "pi-compact"), {})
    lines = ["| scenario | " + " | ".join(f"paper {s} SR" for s in SUITES) + " | paper WIC | ours: pi-compact (warp) "
             "on Meta-World SR | WIC | decision |", "|---" * 9 + "|"]
    for label, name in SCENARIOS:
        srs, w = TABLE3[label]
        m = rows.get(name)
        ours = f"{pct(m['sr'])} | {_wic(m['wic'])} | {m['decision']}" if m else "- | - | -"
        lines.append(f"| {label} | " + " | ".join(f"{s:.1f}" for s in srs) + f" | {w:.2f} | {ours} |")
    lines += ["", f"Ours: `{fam['command']}` (pi-compact)." if fam else _missing("families.json")]
    return "\n".join(lines)


def figure4(load: Load) -> str:
    """Figure 4: fine-tuning after release, (a) to another suite and (b) with one view; the paper's curves end near
    SR 99% and 85-87% with WIC near 100% throughout. Ours: the default preset's rows (robustness_default.json)."""
    r = load("robustness_default.json")
    if r is None:
        return _missing("robustness_default.json")
    rows = {a["name"]: a for a in r["attacks"]}
    lines = ["| paper's panel | paper: SR at the end | paper: WIC | ours | SR | WIC | exact p | decision |",
             "|---" * 8 + "|"]
    for panel, sr, ours in (("(a) cross-dataset (LIBERO-10 to Spatial)", "about 99%", "finetune-cross-dataset"),
                            ("(b) cross-method (one view)", "85-87%", "finetune-one-view")):
        for name in (ours, f"{ours}-clean"):
            a = rows.get(name)
            if a:
                lines.append(f"| {panel if name == ours else 'its innocent control'} | {sr if name == ours else '-'}"
                             f" | {'near 100%' if name == ours else '-'} | {name} | {_attack(a)} |")
    lines += ["", f"Ours: {_robustness_command(['finetune-cross-dataset', 'finetune-one-view'])} (with their "
              "controls); the curves over steps are in docs/robustness.md."]
    return "\n".join(lines)


def table4(load: Load) -> str:
    """Table 4: the trigger-module ablation; ours: ablation.json (the paper's recipe, three seeds)."""
    r = load("ablation.json")
    lines = ["| module | paper params | paper clean | paper watermarked | paper noise | our params | our clean-1 | "
             "our watermarked | our noise-1 |", "|---" * 9 + "|"]
    ours = {} if r is None else {m["module"]: m for m in r["modules"]}

    def mine(m: dict | None) -> str:
        if m is None:
            return "- | - | - | -"
        return " | ".join([f"{m['trainable_params']:,}"] + [
            f"{100 * m['wic'][n]['mean']:.2f} ± {100 * m['wic'][n]['std']:.2f}" for n in ("clean-1", "watermarked",
                                                                                         "noise-1")])

    for module, (params, *wics) in TABLE4.items():
        paper = " | ".join(f"{m:.2f} ± {s:.2f}" for m, s in wics)
        lines.append(f"| {module} | {params} | {paper} | {mine(ours.get(module))} |")
    lines += ["", f"Ours (WIC in %, mean ± std over seeds): `{r['command']}`." if r else _missing("ablation.json")]
    o = load("ablation_ordinary.json")
    if o is not None:
        head = next(m for m in o["modules"] if m["module"] == "head")
        lines.insert(3, f"| head, on ordinary observations | - | - | - | - | {mine(head)} |")
        lines.append(f"The head on ordinary observations (no secret in the trigger queries): `{o['command']}`.")
    return "\n".join(lines)


def table5(load: Load) -> str:
    """Table 5: suppression attacks; ours: the default preset's rows (robustness_default.json)."""
    r = load("robustness_default.json")
    if r is None:
        return _missing("robustness_default.json")
    rows = {a["name"]: a for a in r["attacks"]}
    lines = ["| attack | paper SR | paper WIC | ours | SR | WIC | exact p | decision |", "|---" * 8 + "|"]
    for label, sr, w, name in TABLE5:
        lines.append(f"| {label} | {sr:.1f} | {w:.1f} | {name} | {_attack(rows.get(name))} |")
    lines += ["", f"Ours: {_robustness_command([row[3] for row in TABLE5[1:]])}."]
    return "\n".join(lines)


def table6(load: Load) -> str:
    """Table 6: the baselines; ours: baselines.json (post fine-tuning: its fine-tuned row where it holds one)."""
    r = load("baselines.json")
    if r is None:
        return _missing("baselines.json")
    rows = _rows(r["models"])
    post = next((n for n, m in rows.items() if n.startswith("finetune") and m["role"] == "attacked"), None)
    names = ("watermarked", "clean-1", "noise-1", post)

    def ours(method: str, name: str | None) -> str:
        m = rows.get(name) if name else None
        if m is None:
            return "-"
        if method == "guardvla":
            return _wic(m["guardvla"]["wic"])
        b = m["baselines"][method]
        return f"{b['similarity']:.6f}" if method == "fingerprint" else f"{100 * b['asr']:.2f}"

    lines = ["| method | metric | paper watermarked | clean | noise | post fine-tuning | ours watermarked | clean-1 | "
             "noise-1 | post fine-tuning |", "|---" * 10 + "|"]
    for method, (metric, *paper) in TABLE6.items():
        fmt = "{:.6f}" if method == "fingerprint" else "{:.2f}"
        lines.append(f"| {method} | {metric} | " + " | ".join(fmt.format(v) for v in paper) + " | " +
                     " | ".join(ours(method, n) for n in names) + " |")
    lines += ["", f"Ours: `{r['command']}`" + ("." if post else "; it holds no fine-tuned model yet (issue 38).")]
    return "\n".join(lines)


def table7(load: Load) -> str:
    """Table 7: the warp carrier on OpenVLA-OFT; ours: warp_oft.json once measured."""
    r = load("warp_oft.json")
    rows = {} if r is None else _rows(r["models"])
    lines = ["| scenario | paper SR | paper WIC | ours: oft-compact with the warp carrier SR | WIC | decision |",
             "|---|---|---|---|---|---|"]
    for label, name in SCENARIOS:
        sr, w = TABLE7[label]
        m = rows.get(name)
        ours = f"{pct(m['sr'])} | {_wic(m['wic'])} | {m['decision']}" if m else "- | - | -"
        lines.append(f"| {label} | {sr:.1f} | {w:.2f} | {ours} |")
    lines += ["", f"Ours: `{r['command']}`." if r else _missing("warp_oft.json")]
    return "\n".join(lines)


def figure7(load: Load) -> str:
    """Figure 7: lambda against WIC; the paper: the watermarked model near 100% throughout, clean models higher
    below lambda 7, noise models higher above 9. Ours: sensitivity.json's lambda sweep (mean WIC over seeds)."""
    r = load("sensitivity.json")
    if r is None:
        return _missing("sensitivity.json")
    names = ("watermarked", "clean-1", "noise-1", "heldout-clean-1")
    lines = ["| lambda on | lambda | seeds | " + " | ".join(f"our {n} WIC" for n in names) + " |", "|---" * 7 + "|"]
    for sweep, on in (("lam", "the triplet loss"), ("lam_cls", "the classification loss")):
        for p in r["sweeps"].get(sweep, []):
            lines.append(f"| {on} | {p['value']:g} | {p['seeds']} | " +
                         " | ".join(_wic(p["wic"].get(n, {}).get("mean")) for n in names) + " |")
    if "lam_cls" not in r["sweeps"]:
        lines.append("| the classification loss | (not measured yet: `--lam-cls`) | | | | | |")
    lines += ["", f"Ours (WIC in %, mean over seeds): `{r['command']}`."]
    return "\n".join(lines)


def table8(load: Load) -> str:
    """Table 8: the training overhead; ours: the main job's stages (demo.json) and the families' training."""
    d, fam = load("demo.json"), load("families.json")
    lines = ["| stage | variant | paper steps | paper runtime | paper GPU hours |", "|---|---|---|---|---|"]
    lines += [f"| {' | '.join(row)} |" for row in TABLE8]
    if d:
        st = d["demo_stage_minutes"]
        cpu = d.get("cpu") or {}
        lines += ["", f"Ours on {cpu.get('cpu', 'a CPU')} ({cpu.get('cpu_capability', '-')}, {cpu.get('cpu_count')} "
                  "cores; the default preset, every model of the plan): "
                  f"protect {st['protect_minutes']:.1f} min (demonstrations and the plan's fine-tunes), co-training "
                  f"{st['cotrain_minutes']:.1f}, calibration {st['calibrate_minutes']:.1f}, verification "
                  f"{st['verify_minutes']:.1f}, {d['demo_minutes']:.1f} in all: `{d['command'].strip()}`."]
    if fam:
        lines.append("The families (minutes): " + "; ".join(
            f"{r['family']}: variants {r['training_minutes']['variants']:.1f} for "
            f"{r['training_minutes']['variant_count']}, co-training {r['timings']['cotrain_minutes']:.1f}"
            for r in fam["runs"]) + f" (`{fam['command']}`).")
    return "\n".join(lines)


TABLES = {"paper_table2": table2, "paper_table3": table3, "paper_figure4": figure4, "paper_table4": table4,
          "paper_table5": table5, "paper_table6": table6, "paper_table7": table7, "paper_figure7": figure7,
          "paper_table8": table8}
