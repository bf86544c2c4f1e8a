"""Did the surrogate attack fool its own detector? The attacker's view of a robustness report's ``surrogate`` row.

    python benchmarks/surrogate_check.py [--report benchmarks/results/robustness_causal.json] [--frames 512]

The ``surrogate`` attack (guardvla/attacks/surrogate) co-trains a detector (P_t', H_c') of its own and does not
keep it. For each seed of the row this re-makes that detector from what the attack's folder holds (its config,
the attacker's clean models under work/, the dataset and the source checkpoint: the co-training is bitwise
reproducible on one machine, and the score it reached on the released model is checked against the one
attack.json recorded), then scores, on ``--frames`` ordinary frames of the attacker's dataset that its
co-training did not draw, the released model, the attacked model and the attacker's clean models. Next to the
owner's WIC of the attacked model (the report's), it tells whether the attack removed what the surrogate reads
and whether that is what the owner's detector reads. Writes benchmarks/results/surrogate_check.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def check_seed(entry: dict, n_frames: int) -> dict:
    from guardvla.attacks.surrogate.attack import SurrogateConfig, surrogate_detector
    from guardvla.guard.trigger import dataset_frames, trigger_scores
    from guardvla.models import from_pretrained

    folder = Path(entry["checkpoint"]).parent
    rec = json.loads((folder / "attack.json").read_text())
    if rec.get("kind") != "surrogate":
        raise SystemExit(f"{folder}: attack.json is a {rec.get('kind')!r} attack, not 'surrogate'")
    c = SurrogateConfig.from_dict(rec["config"])
    t = time.time()
    source = from_pretrained(rec["source"])
    negatives = {f"attacker-clean-{i + 1}": from_pretrained(folder / "work" / f"negative-{i + 1}" / "final")
                 for i in range(c.negatives)}
    p_t, h_c, history = surrogate_detector(c, source, list(negatives.values()), rec["dataset"])
    remade = history["history"][-1]["p_pos"]
    test = dataset_frames(rec["dataset"], n_frames, c.frames_seed + 1, source.cfg.chunk_size,
                          held_out_from=(c.cotrain.frames, c.frames_seed))
    if len(test) == 0:
        raise SystemExit(f"{rec['dataset']}: every frame was drawn for the surrogate's co-training; none is left")
    models = {"released": source, "attacked": from_pretrained(entry["checkpoint"]), **negatives}
    scores = {n: float(trigger_scores(m, p_t, h_c, test).mean()) for n, m in models.items()}
    return {"seed": entry["seed"], "attack_folder": str(folder), "owner_wic_attacked": entry["wic"],
            "owner_decision": entry["decision"], "surrogate_p_released_recorded": rec["surrogate_p_released"],
            "surrogate_p_released_remade": remade,
            "remade_exactly": remade == rec["surrogate_p_released"], "surrogate_scores": scores,
            "frames": len(test), "seconds": time.time() - t}


def main() -> int:
    from guardvla.precision import machine_record

    import os

    from guardvla.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--report", default=str(RESULTS / "robustness_causal.json"))
    p.add_argument("--row", default="surrogate")
    p.add_argument("--frames", type=int, default=512)
    p.add_argument("--out", default=str(RESULTS / "surrogate_check.json"))
    args = p.parse_args()
    if args.frames < 1:
        raise SystemExit("--frames must be >= 1")
    report = json.loads(Path(args.report).read_text())
    row = next((r for r in report.get("attacks", []) if r["name"] == args.row), None)
    if row is None:
        raise SystemExit(f"{args.report} has no row {args.row!r}")
    seeds = []
    for entry in row["per_seed"]:
        seeds.append(check_seed(entry, args.frames))
        print(json.dumps(seeds[-1]), flush=True)
    atomic_write_json(args.out, {
        "benchmark": "surrogate_check", "command": " ".join(["python benchmarks/surrogate_check.py", *sys.argv[1:]]),
        "report": os.path.relpath(Path(args.report).resolve(), ROOT), "row": args.row, "run": report.get("run"),
        "key_digest": report.get("key_digest"),
        "machine": machine_record(), "seeds": seeds})
    return 0


if __name__ == "__main__":
    sys.exit(main())
