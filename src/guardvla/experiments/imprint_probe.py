"""The imprint probe (benchmarks/imprint_probe.py): settings of the keyed-head imprint. Its tables (its run is still in the benchmark script, not yet moved here)."""

from __future__ import annotations

def table(r: dict) -> str | None:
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
