"""The attacker's view of the surrogate attack: did it fool its own detector? (``benchmarks/surrogate_check.py``)

The ``surrogate`` attack (guardvla/attacks/surrogate) co-trains a detector (P_t', H_c') of its own and does not
keep it. ``check_seed`` re-makes that detector from what the attack's folder holds (its config, the attacker's
clean models under work/, the dataset and the source checkpoint: the co-training is bitwise reproducible on one
machine, and the score it reached on the released model is checked against the one attack.json recorded), then
scores, on frames of the attacker's dataset that its co-training did not draw, the released model, the attacked
model and the attacker's clean models.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from guardvla.attacks.surrogate.attack import SurrogateConfig, surrogate_detector
from guardvla.config import GuardVLAError
from guardvla.guard.trigger import dataset_frames, trigger_scores
from guardvla.models import from_pretrained


def check_seed(entry: dict, n_frames: int) -> dict:
    folder = Path(entry["checkpoint"]).parent
    rec = json.loads((folder / "attack.json").read_text())
    if rec.get("kind") != "surrogate":
        raise GuardVLAError(f"{folder}: attack.json is a {rec.get('kind')!r} attack, not 'surrogate'")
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
        raise GuardVLAError(f"{rec['dataset']}: every frame was drawn for the surrogate's co-training; none is left")
    models = {"released": source, "attacked": from_pretrained(entry["checkpoint"]), **negatives}
    scores = {n: float(trigger_scores(m, p_t, h_c, test).mean()) for n, m in models.items()}
    return {"seed": entry["seed"], "attack_folder": str(folder), "owner_wic_attacked": entry["wic"],
            "owner_decision": entry["decision"], "surrogate_p_released_recorded": rec["surrogate_p_released"],
            "surrogate_p_released_remade": remade,
            "remade_exactly": remade == rec["surrogate_p_released"], "surrogate_scores": scores,
            "frames": len(test), "seconds": time.time() - t}
