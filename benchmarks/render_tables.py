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
DOCS = (ROOT / "README.md", ROOT / "docs" / "carriers.md")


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


TABLES = {"benign": benign_table, "carriers": carriers_table}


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
