"""Where a fine-tuning attack's WIC goes: the attacked models of a robustness report with one part put back
(``benchmarks/robustness_parts.py`` runs it).

Trigger mode reads H_c(L(text, P_t(V(x)), proprio, queries)): the vision encoder V, the LLM L and the embeddings
that enter L (text embedding, proprio projector, action queries); the benign projector and action head are
swapped out. For each row and seed of a robustness report (run that study first), on the
trigger queries the row was verified on (its cached benign-mode observations), this scores

  - the attacked model and the released one;
  - ``restored``: the attacked model with one part replaced by the released model's (does putting it back bring
    the WIC back?);
  - ``transplanted``: the released model with one part taken from the attacked one (does changing it alone
    remove the WIC?);
  - ``relative_change``: ||W_attacked - W_released|| / ||W_released|| over each part's weights.

Scoring only (no training, no rollouts).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Callable, Sequence

from guardvla.config import GuardVLAError
from guardvla.experiments.robustness import verification_suite
from guardvla.guard.key import load_key
from guardvla.guard.trigger import trigger_scores
from guardvla.guard.verify import Observed, query_frames
from guardvla.io import atomic_write_json
from guardvla.models import from_pretrained
from guardvla.precision import machine_record
from guardvla.stages.method import key_dir

PARTS = {"vision": ("vision",), "llm": ("llm",), "embeddings": ("text_embed", "proprio_projector", "queries")}
"""The parts of the trigger path, by the VLA attributes that hold them."""
DEFAULT_ROWS = ["finetune-lora", "finetune-one-view", "finetune-cross-dataset", "distill"]


def with_parts(model, donor, attrs):
    """A copy of ``model`` whose ``attrs`` are ``donor``'s."""
    out = copy.deepcopy(model)
    for a in attrs:
        setattr(out, a, copy.deepcopy(getattr(donor, a)))
    return out


def relative_change(attacked, released, attrs) -> float:
    import torch

    num = den = 0.0
    for a in attrs:
        x, y = getattr(attacked, a), getattr(released, a)
        pairs = [(x, y)] if isinstance(x, torch.nn.Parameter) else \
            zip(x.state_dict().values(), y.state_dict().values())
        for u, v in pairs:
            if u.shape == v.shape and u.is_floating_point():
                num += float((u.detach().float() - v.detach().float()).pow(2).sum())
                den += float(v.detach().float().pow(2).sum())
    return (num / den) ** 0.5 if den else float("nan")


def run(cfg, src: Path, out_path: Path, rows_wanted: Sequence[str] = DEFAULT_ROWS, command: str = "",
        log: Callable[[str], None] = print) -> dict:
    """Score the rows of the robustness report ``src`` part by part (scoring only: no training, no rollouts)."""
    import numpy as np

    if not src.is_file():
        raise GuardVLAError(f"{src} is missing: run benchmarks/robustness.py first")
    bench = json.loads(src.read_text())
    rows = {r["name"]: r for r in bench["attacks"]}
    wanted = list(rows_wanted)
    missing = [r for r in wanted if r not in rows or "per_seed" not in rows[r]]
    if missing:
        raise GuardVLAError(f"rows {missing} are not in {src} (measured: {', '.join(rows)})")
    key = load_key(key_dir(cfg))
    released_by_seed = {p["seed"]: Path(p["checkpoint"]) for p in rows["none"]["per_seed"]}
    out = {"benchmark": "robustness_parts", "command": command,
           "run": cfg.name, "key": str(key.path), "parts": {k: list(v) for k, v in PARTS.items()}, "rows": [],
           "machine": machine_record()}
    for row in wanted:
        _, obs_name = verification_suite(cfg, row)
        for point in rows[row]["per_seed"]:
            ckpt = Path(point["checkpoint"])
            if not ckpt.is_dir():  # a row the robustness report kept on another machine
                raise GuardVLAError(f"{row} seed {point['seed']}: {ckpt} does not exist here: run benchmarks/robustness.py "
                                 f"--rerun --rows {row} --out {src} first")
            attacked, released = from_pretrained(ckpt).eval(), from_pretrained(released_by_seed[point["seed"]]).eval()
            obs = Observed.load(ckpt.parent / obs_name)

            def wic(model) -> float:
                return float(np.mean(trigger_scores(model, key.projector, key.head, query_frames(model, obs, key))))

            rec = {"row": row, "seed": point["seed"], "checkpoint": str(ckpt), "queries": len(obs.images),
                   "wic_attacked": wic(attacked), "wic_released": wic(released), "wic_in_table": point["wic"],
                   "restored": {k: wic(with_parts(attacked, released, v)) for k, v in PARTS.items()},
                   "transplanted": {k: wic(with_parts(released, attacked, v)) for k, v in PARTS.items()},
                   "relative_change": {k: relative_change(attacked, released, v) for k, v in PARTS.items()}}
            if abs(rec["wic_attacked"] - point["wic"]) > 1e-3:  # another key, model or queries than the table's
                raise GuardVLAError(f"{row} seed {point['seed']}: WIC {rec['wic_attacked']:.4f} here, {point['wic']:.4f} "
                                 f"in {src}: run benchmarks/robustness.py --rerun --rows {row} --out {src} first")
            out["rows"].append(rec)
            log(json.dumps(rec))
            atomic_write_json(out_path, out)
    summary = {}
    for row in wanted:
        recs = [r for r in out["rows"] if r["row"] == row]
        summary[row] = {f: float(np.mean([r[f] for r in recs])) for f in ("wic_attacked", "wic_released")}
        for f in ("restored", "transplanted", "relative_change"):
            summary[row][f] = {k: float(np.mean([r[f][k] for r in recs])) for k in PARTS}
    out["summary"] = summary
    atomic_write_json(out_path, out)
    return out


# --- tables -----------------------------------------------------------------------------------------------
def table(r: dict) -> str | None:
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
