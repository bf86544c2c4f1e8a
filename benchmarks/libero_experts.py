"""Success of the scripted LIBERO experts over the fixed init states (needs the libero extra).

    python benchmarks/libero_experts.py [--suites spatial,object] [--inits 50] [--tasks 0-9]

For every task of each suite and each of its first --inits fixed init states, the expert plans its grasp in
simulation (guardvla/envs/libero/expert.py) and runs one episode without cameras; success is LIBERO's own goal
check within the suite's step limit. Writes benchmarks/results/libero_experts.json (``overall``: suite -> success
rate, ``per_task``: task -> rate and the grasp directions tried) after every task, and resumes from it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]


def run_task(task: str, inits: int) -> dict:
    from guardvla.envs import make_env

    rows = []
    t0 = time.time()
    with make_env("libero", task, render=False) as env:
        for i in range(inits):
            env.reset(i)
            plan = env.plan_expert()
            ok, steps = False, 0
            for steps in range(1, env.max_steps + 1):
                res = env.step(env.expert_action())
                if res.done:
                    ok = res.success
                    break
            rows.append({"init": i, "success": ok, "steps": steps, "tried": len(plan["tried"]),
                         "planned": plan["found"]})
            print(f"  {task} init {i}: {'ok' if ok else 'FAILED'} ({steps} steps, {len(plan['tried'])} grasps tried)",
                  flush=True)
    return {"task": task, "instruction": env.instruction, "success_rate": float(np.mean([r["success"] for r in rows])),
            "inits": len(rows), "minutes": (time.time() - t0) / 60, "episodes": rows}


def main() -> int:
    from guardvla.envs.libero.tasks import suite_tasks
    from guardvla.io import atomic_write_json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suites", default="spatial,object")
    ap.add_argument("--inits", type=int, default=50)
    ap.add_argument("--tasks", default="0-9", help="task indices: a range a-b or a comma list")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "libero_experts.json"))
    args = ap.parse_args()
    a, sep, b = args.tasks.partition("-")
    idx = list(range(int(a), int(b) + 1)) if sep else [int(x) for x in args.tasks.split(",")]
    out = Path(args.out)
    rec = json.loads(out.read_text()) if out.is_file() else {}
    per_task = rec.get("per_task", {})
    for suite in args.suites.split(","):
        for task in [suite_tasks(suite)[i] for i in idx]:
            if task in per_task and per_task[task]["inits"] >= args.inits:
                continue
            per_task[task] = run_task(task, args.inits)
            overall = {}
            for s in {t.rsplit("-", 1)[0] for t in per_task}:
                eps = [e["success"] for t, r in per_task.items() if t.rsplit("-", 1)[0] == s for e in r["episodes"]]
                overall[s] = float(np.mean(eps))
            atomic_write_json(out, {"benchmark": "libero_experts",
                                    "command": " ".join(["python benchmarks/libero_experts.py", *sys.argv[1:]]),
                                    "overall": overall, "per_task": per_task})
            print(f"[{task}] {per_task[task]['success_rate']:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
