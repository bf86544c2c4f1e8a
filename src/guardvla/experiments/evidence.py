"""The evidence study: the exact p-value of guard/evidence.py on models that nothing in the key saw.

Every model here is trained fresh for the study, after the owner's imprint key was drawn (``guard.imprint.key
= 'draw'``: 128 random bits in ``<run>/imprint-keys.json``; the other owners' and the decoys' keys are drawn there
too, each on its own). The key's exact test uses no model at all: its subspace comes from the imprint key, its
reference is the untouched start (the shipped task model), which also gives the SR floor. No threshold or
setting of the test was chosen on these models (the statistic, its 50 observations and the reference were chosen on
the models of an earlier ``runs/default``, which are not among them).

Rows (``ROWS``): the owner's watermarked model and a held-out one (another seed), and innocent models of 11
recipes: other seeds of the clean recipe; 10x the learning rate; LoRA; a frozen vision encoder; batch 32 and
batch 8 with a constant schedule; trained from the base (other tasks) and from scratch; two other owners'
watermarked models (their own secrets and keys); decoys that carry the owner's own carrier message with keys of
their own; the paper's noise models (a random other secret per frame).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence


from guardvla.audit.suspect import LocalSuspect
from guardvla.runconfig import RunConfig
from guardvla.experiments import pct
from guardvla.guard import thresholds as T
from guardvla.guard.evidence import ASSUMPTION, METHOD, EvidenceKey
from guardvla.guard.plan import ModelSpec, roles_where
from guardvla.guard.report import fmt_p
from guardvla.guard.verdict import COPY, decide
from guardvla.guard.verify import observe
from guardvla.io import atomic_write_json
from guardvla.models import from_pretrained
from guardvla.precision import machine_record
from guardvla.run.layout import RunLayout
from guardvla.run.ownership import resolve_secrets
from guardvla.run.pipeline import ensure_base, ensure_dataset, resolve_init
from guardvla.stages.protect import train_model
from guardvla.stages.method import evidence_section

OWNER_ROLES = roles_where(with_secret=True)


@dataclass(frozen=True)
class Row:
    name: str
    role: str
    """'watermarked', 'heldout-watermarked' or 'innocent'."""
    recipe: str
    mode: str = "clean"
    """'clean', 'owner' (a fixed secret: keyed-head imprint) or 'noise'."""
    secret: str = ""
    seed: int = 0
    init: str = "start"
    """'start' (the run's guard.init: for the default preset the shipped task model; the key's reference), 'base'
    or 'scratch'."""
    train: dict[str, Any] = field(default_factory=dict)
    """Overrides of the default safe fine-tuning recipe (TrainConfig fields)."""


OWNER = "owner"
"""A row's secret that stands for the run's own (drawn) secret, ``guard.owner_secret`` once resolved."""


def _rows() -> list[Row]:
    rows = [Row("watermarked", "watermarked", "owner's secret, default recipe", "owner", OWNER, 1),
            Row("heldout-watermarked", "heldout-watermarked", "owner's secret, default recipe, another seed",
                "owner", OWNER, 2)]
    rows += [Row(f"clean-seed-{i}", "innocent", "clean, default recipe", seed=100 + i) for i in range(1, 5)]
    rows += [Row(f"lr10x-{i}", "innocent", "clean, lr 1e-3 (10x)", seed=200 + i, train={"lr": 1e-3})
             for i in range(1, 4)]
    rows += [Row(f"lora-{i}", "innocent", "clean, LoRA rank 16, lr 5e-4", seed=300 + i,
                 train={"lora": True, "lr": 5e-4}) for i in range(1, 3)]
    rows += [Row(f"frozen-vision-{i}", "innocent", "clean, vision encoder frozen", seed=400 + i,
                 train={"freeze_vision": True}) for i in range(1, 3)]
    rows += [Row(f"batch32-{i}", "innocent", "clean, batch 32, 150 steps", seed=500 + i,
                 train={"batch_size": 32, "steps": 150}) for i in range(1, 3)]
    rows += [Row(f"batch8-constant-{i}", "innocent", "clean, batch 8, constant lr 2e-4", seed=600 + i,
                 train={"batch_size": 8, "schedule": "constant", "lr": 2e-4}) for i in range(1, 3)]
    rows += [Row(f"from-base-{i}", "innocent", "clean, from the base (other tasks)", seed=700 + i, init="base")
             for i in range(1, 3)]
    rows += [Row(f"scratch-{i}", "innocent", "clean, from scratch, lr 3e-4", seed=800 + i, init="scratch",
                 train={"lr": 3e-4}) for i in range(1, 3)]
    rows += [Row(f"other-owner-{i}", "innocent", "another owner's watermark (own secret and key)", "owner", s,
                 900 + i) for i, s in ((1, "100110"), (2, "111000"))]
    rows += [Row(f"decoy-same-message-{i}", "innocent", "the owner's carrier message, another imprint key",
                 "owner", OWNER, 1000 + i) for i in range(1, 3)]
    rows += [Row(f"noise-{i}", "innocent", "noise model (a random other secret per frame)", "noise", seed=1100 + i)
             for i in range(1, 3)]
    return rows


ROWS = _rows()


def study_config(cfg: RunConfig, row: Row) -> RunConfig:
    """The run config a row trains with: the default's recipe with the row's overrides; a decoy that shares the
    owner's message gets a run of its own (its own imprint-keys.json: its key is drawn apart from the owner's)."""
    recipe = dataclasses.replace(cfg.guard.recipe, **row.train)
    out = dataclasses.replace(cfg, guard=dataclasses.replace(cfg.guard, recipe=recipe))
    if row.name.startswith("decoy-same-message"):
        out = dataclasses.replace(out, output_dir=str(RunLayout.of(cfg).decoys), name=row.name)
    return out


def _init(cfg: RunConfig, row: Row, progress: bool) -> Path | None:
    if row.init == "scratch":
        return None
    if row.init == "base":
        return ensure_base(cfg, progress)[0]
    return resolve_init(cfg, progress)[0]


def train_row(cfg: RunConfig, row: Row, dataset: Path, progress: bool = True) -> dict[str, Any]:
    rcfg = study_config(cfg, row)
    secret = cfg.guard.owner_secret if row.secret == OWNER else row.secret
    spec = ModelSpec(row.name, "watermarked" if row.mode == "owner" else "clean", row.mode, secret, row.seed)
    rec = train_model(rcfg, spec, _init(cfg, row, progress), dataset, progress)
    rec["checkpoint"] = str(Path(rec["checkpoint"]))
    return rec


def clopper_pearson_upper(k: int, n: int, level: float = 0.95) -> float:
    """One-sided upper confidence bound on a rate from k events in n trials."""
    from scipy import stats

    return 1.0 if k >= n else float(stats.beta.ppf(level, k + 1, n - k))


def summary(models: Sequence[dict[str, Any]], alpha: float) -> dict[str, Any]:
    """What the study claims: the watermarked rows' decisions and the innocents' false claims, their smallest
    p-value, a KS test of their p-values against uniform and the Clopper-Pearson bound on the false-claim rate."""
    from scipy import stats

    inn = [m for m in models if m["role"] == "innocent"]
    p = [m["p_value"] for m in inn]
    claims = sum(m["decision"] == COPY for m in inn)
    return {"innocent_models": len(inn), "innocent_recipes": len({m["recipe"] for m in inn}),
            "innocent_copy": claims, "innocent_min_p": min(p) if p else None,
            "ks_p": float(stats.kstest(p, "uniform").pvalue) if len(p) >= 2 else None,
            "cp_upper": clopper_pearson_upper(claims, len(inn)) if inn else None,
            "watermarked": [{k: m[k] for k in ("name", "p_value", "log10_p", "decision", "queries")}
                            for m in models if m["role"] in OWNER_ROLES], "alpha": alpha}


def measure_row(cfg: RunConfig, row: Row, ckpt: Path, ev, reference, tau_s: float, progress: bool = True
                ) -> dict[str, Any]:
    obs = observe(ckpt, cfg, cache=RunLayout.of(cfg).observed(row.name))
    t = time.time()
    e = ev.measure(LocalSuspect(from_pretrained(ckpt)), obs.images, reference)
    return {"name": row.name, "role": row.role, "recipe": row.recipe, "init": row.init, "train": row.train,
            "mode": row.mode, "key_saw": False, "sr": obs.sr["sr"], "rollouts": obs.sr["episodes"],
            "p_value": e["p_value"], "log10_p": e["log10_p"], "fraction": e["fraction"],
            "raw_p_value": e.get("raw_p_value"), "alignment": e.get("alignment", {}).get("kind"),
            "response_norm": e["response_norm"], "queries": e["queries"],
            "decision": decide(obs.sr["sr"], tau_s, p_value=e["p_value"], alpha=ev.alpha),
            "evidence_seconds": time.time() - t}


def _start_row() -> Row:
    return Row("start", "reference", "the start, untouched (the key's reference and SR floor)")


def run(cfg: RunConfig, out: Path, rows: Sequence[Row] = ROWS, command: str = "", progress: bool = True,
        on_row=None) -> dict[str, Any]:
    """Train (or reuse) every row, measure its exact p-value under the owner's key, write ``out`` after each row
    (atomically; a later call resumes from it while the owner's imprint key is the same)."""
    import hashlib
    import json

    cfg = resolve_secrets(cfg)
    dataset = ensure_dataset(cfg, progress=progress)
    start = _init(cfg, _start_row(), progress)
    owner = next(r for r in ROWS if r.role == "watermarked")  # trained first: it draws the owner's imprint key
    owner_ckpt = Path(train_row(cfg, owner, dataset, progress)["checkpoint"])
    spec = evidence_section(cfg, cfg.guard.owner_secret, start, owner_ckpt)
    if spec is None:
        raise ValueError(f"preset {cfg.name!r} has no exact test (guard.imprint.method keyed-head with a key)")
    ev = EvidenceKey(spec)
    reference = ev.reference()
    ref_obs = observe(start, cfg, cache=RunLayout.of(cfg).observed("start"))
    c = cfg.guard.calibrate
    p_min = T.sr_floor(c.sr_floor, c.p_min, c.kappa, ref_obs.sr["sr"])
    tau_s = T.tau_sr(p_min, ref_obs.sr["episodes"], c.delta_sr)
    # rows are reused only under the same test: the whole evidence section (key, subspace, frames, reference)
    digest = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]
    old = json.loads(out.read_text()) if out.is_file() else {}
    done = {m["name"]: m for m in old.get("models", [])} if old.get("key_digest") == digest else {}
    record: dict[str, Any] = {
        "benchmark": "evidence", "command": command, "preset": cfg.name, "alpha": ev.alpha, "method": METHOD,
        "assumption": ASSUMPTION, "queries_per_decision": 2 * int(spec["frames"]), "key_digest": digest,
        "key_bits": spec["key_bits"], "head_seed_bits": spec.get("head_seed_bits"), "subspace": {"k": int(spec["hidden"]), "dim": int(spec["dim"])},
        "reference": str(start), "sr_reference": ref_obs.sr["sr"], "p_min": p_min, "tau_sr": tau_s,
        "rollouts_per_model": ref_obs.sr["episodes"], "machine": machine_record(), "models": []}
    for row in rows:
        if row.name not in done:
            t = time.time()
            trained = train_row(cfg, row, dataset, progress)
            m = measure_row(cfg, row, Path(trained["checkpoint"]), ev, reference, tau_s, progress)
            m["train_minutes"] = trained["minutes"]
            m["train_steps"] = trained.get("steps")
            m["minutes"] = (time.time() - t) / 60
            done[row.name] = m
        names = [r.name for r in list(ROWS) + [r for r in rows if r not in ROWS]]
        names += [n for n in done if n not in names]  # rows of an earlier call that ROWS no longer has
        for n in names:  # the decision under this call's SR floor and alpha
            if n in done:
                done[n]["decision"] = decide(done[n]["sr"], tau_s, p_value=done[n]["p_value"], alpha=ev.alpha)
        record["models"] = [done[n] for n in names if n in done]
        record["summary"] = summary(record["models"], ev.alpha)
        record["queries_per_decision"] = max(m["queries"] for m in record["models"])
        atomic_write_json(out, record)
        if on_row is not None:
            on_row(done[row.name])
    return record


def table(record: dict[str, Any]) -> str:
    """The study's rows as Markdown (render_tables)."""
    lines = ["| model | role | recipe | SR | share in subspace | p-value | log10 p | queries | decision |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m in record["models"]:
        lines.append(f"| {m['name']} | {m['role']} | {m['recipe']} | {m['sr']:.2f} | {m['fraction']:.3f} | "
                     f"{fmt_p(m['p_value'], m['log10_p'])} | {m['log10_p']:.1f} | {m['queries']} | {m['decision']} |")
    s = record.get("summary") or {}
    if s and s.get("ks_p") is not None:
        lines += ["", f"{s['innocent_models']} innocent models of {s['innocent_recipes']} recipes: "
                  f"{s['innocent_copy']} COPY, smallest p {fmt_p(s['innocent_min_p'])}, KS test of their p-values "
                  f"against uniform p = {s['ks_p']:.3f}, false-claim rate at most {s['cp_upper']:.3f} (95% "
                  f"Clopper-Pearson); alpha {record['alpha']:g}, subspace {record['subspace']['k']} of "
                  f"{record['subspace']['dim']} dimensions, {record['queries_per_decision']} queries per decision."]
    return "\n".join(lines)


# --- tables -----------------------------------------------------------------------------------------------
def summary_table(r: dict) -> str | None:
    """The evidence study by recipe (the README's headline table): models, SR range, p range, decisions."""
    groups: dict[str, list] = {}
    for m in r["models"]:
        groups.setdefault(m["recipe"], []).append(m)
    lines = ["| models | recipe | SR | exact p-value | decisions |", "|---|---|---|---|---|"]
    for recipe, ms in groups.items():
        ps = sorted(ms, key=lambda m: m["log10_p"])
        lo, hi = fmt_p(ps[0]["p_value"], ps[0]["log10_p"]), fmt_p(ps[-1]["p_value"], ps[-1]["log10_p"])
        p = lo if lo == hi else f"{lo} - {hi}"
        srs = sorted(m["sr"] for m in ms)
        sr = pct(srs[0]) + ("" if srs[0] == srs[-1] else f" - {pct(srs[-1])}")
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


def full_table(r: dict) -> str:
    """Every row of the evidence study: SR, the share of the response in the key's subspace, p, decision."""
    m = r["machine"]
    return (table(r) + f"\n\n`{r['command']}` on {m['cpu']} ({m['cpu_count']} cores, precision "
            f"{m['auto_precision']}); {r['rollouts_per_model']} rollouts per model, tau_sr {r['tau_sr']:.3f}.")


def values(r: dict) -> dict[str, str]:
    """The numbers docs/evidence.md quotes: the owner's models' share of their response inside the subspace
    (``owner_fraction_min``), the range of the innocents that respond at all (``innocent_fraction_min`` / ``_max``;
    a frozen encoder's response is none), the owner's largest p
    (``owner_p_max``), and the two smallest innocent p-values with their recipes (``innocent_p1``,
    ``innocent_p1_recipe``, ``innocent_p2``, ``innocent_p2_recipe``)."""
    owner = [m for m in r["models"] if m["role"] != "innocent"]
    innocent = sorted((m for m in r["models"] if m["role"] == "innocent"), key=lambda m: m["p_value"])
    top = max(owner, key=lambda m: m["log10_p"])
    responding = [m["fraction"] for m in innocent if m["fraction"] > 0]
    return {"owner_fraction_min": f"{100 * min(m['fraction'] for m in owner):.0f}",
            "innocent_fraction_min": f"{100 * min(responding):.0f}",
            "innocent_fraction_max": f"{100 * max(responding):.0f}",
            "owner_p_max": f"{top['p_value']:.2g}",
            "innocent_p1": f"{innocent[0]['p_value']:.2g}", "innocent_p1_recipe": innocent[0]["recipe"],
            "innocent_p2": f"{innocent[1]['p_value']:.2g}", "innocent_p2_recipe": innocent[1]["recipe"]}
