"""The families study: SR and WIC of the clean, watermarked and noise models of every compact family on the
embedded default (``benchmarks/families.py`` runs it).

Each family runs ``guardvla demo`` with its preset (oft-compact: ``paper``; the others: the preset of their name,
docs/families.md): base and task model, safe fine-tuning of the plan's models, co-training, calibration and
verification. Demos resume, so a stopped run continues where it was and finished families are read back. The
report (field ``families``: one row per family and model, with ``family``, ``role``, ``sr``, ``wic``,
``decision``) is written after every family.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Sequence

from guardvla.config import GuardVLAError, apply_overrides
from guardvla.experiments import pct
from guardvla.io import atomic_write_json
from guardvla.models import create_model
from guardvla.precision import machine_record
from guardvla.run.layout import RunLayout
from guardvla.run.pipeline import ensure_base
from guardvla.run.presets import get_preset
from guardvla.stages.demo import run_demo
from guardvla.stages.method import run_dir

PRESET = {"oft-compact": "paper", "adapter-compact": "adapter-compact", "pi-compact": "pi-compact"}


def run(families: Sequence[str], out: Path, overrides: Sequence[str] = (), smoke: bool = False, command: str = "",
        progress: bool = True, log: Callable[[str], None] = print) -> dict:
    """Every family's demo (``smoke``: the smoke preset with each family's model, a path check, not a result)."""
    unknown = [f for f in families if f not in PRESET]
    if unknown:
        raise GuardVLAError(f"unknown families {unknown}; families: {', '.join(PRESET)}")
    report = json.loads(out.read_text()) if out.is_file() else {}
    report.update(benchmark="families", command=command, machine=machine_record())
    done = {r["family"]: r for r in report.get("runs", [])}
    for family in families:
        if smoke:
            cfg = apply_overrides(get_preset("smoke"), [f"model.family={family}", f"name=smoke-{family}", *overrides])
        else:
            cfg = apply_overrides(get_preset(PRESET[family]), list(overrides))
        t0 = time.time()
        demo = run_demo(cfg, progress=progress)
        minutes = (time.time() - t0) / 60
        rows = [{"family": family, "name": m["name"], "role": m["role"], "sr": m["sr"], "wic": m["wic"],
                 "decision": m["decision"]} for m in demo["models"]]
        done[family] = {"family": family, "preset": PRESET[family], "run": str(run_dir(cfg)),
                        "parameters": parameter_count(cfg), "tau_sr": demo["tau_sr"], "tau_wic": demo["tau_wic"],
                        "carrier": cfg.guard.carrier, "timings": demo.get("timings"),
                        "training_minutes": training_minutes(cfg), "minutes_this_call": minutes, "rows": rows}
        log(f"[{family}] " + ", ".join(f"{r['name']} SR {r['sr']:.2f} WIC {r['wic']:.4f} {r['decision']}" for r in rows))
        report["runs"] = [done[f] for f in PRESET if f in done]
        report["families"] = [r for run_ in report["runs"] for r in run_["rows"]]
        atomic_write_json(out, report)
    return report


def training_minutes(cfg) -> dict:
    """Minutes of the trainings behind a family's demo, each summed over its resumed runs (read from protect.json
    and the cache, so a family read back reports what its trainings cost when they ran): the base pretraining,
    the task model (the variants' start, ``guard.init=task``) and the variants' safe fine-tunes together."""
    protect = json.loads(RunLayout.of(cfg).protect_record.read_text())
    init, base, task = protect["init"], {}, {}  # init: the variants' start and what it cost
    if init["init"] == "base":
        base = init
    elif init["init"] == "task":
        task, base = init, ensure_base(cfg, progress=False)[1]  # cached by the demo: read back, not trained
    variants = [m for m in protect["models"] if m["role"] != "base"]  # the base role is the base model, untrained
    return {"base": base.get("train_minutes"), "task_model": task.get("train_minutes"),
            "variants": sum(m["minutes"] for m in variants), "variant_count": len(variants),
            "shipped": [n for n, rec in (("base", base), ("task_model", task)) if rec.get("shipped")]}


def parameter_count(cfg) -> int:
    return sum(p.numel() for p in create_model(cfg.model, ["x"]).parameters())


# --- tables -----------------------------------------------------------------------------------------------
def table(r: dict) -> str | None:
    lines = ["| family | model | role | SR | WIC | decision |", "|---|---|---|---|---|---|"]
    for row in r["families"]:
        lines.append(f"| {row['family']} | {row['name']} | {row['role']} | {pct(row['sr'])} | {row['wic']:.4f} | "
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
