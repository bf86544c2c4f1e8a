"""Success of the scripted LIBERO experts over the fixed init states (needs the libero extra).

    python benchmarks/libero_experts.py [--suites spatial,object] [--inits 50] [--tasks 0-9] [--out FILE]
                                        [--merge SHARD.json ...]

For every task of each suite and each of its first --inits fixed init states, the expert plans its grasp in
simulation (guardvla/envs/libero/expert.py) and runs one episode without cameras; success is LIBERO's own goal
check within the suite's step limit. Writes benchmarks/results/libero_experts.json (``overall``: suite -> success
rate over the tasks measured, ``measured``: suite -> tasks and episodes so far, ``per_task``: task -> rate, the
grasp directions tried, its minutes and the machine that measured them) after every task, and resumes from it. Shards in parallel processes: each with its own
--out (e.g. ``--suites object --out runs/experts-object.json``), then ``--merge`` them into the report (that call
then runs whatever of --suites, --tasks and --inits the report still lacks).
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
    from guardvla.precision import machine_record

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
            "inits": len(rows), "minutes": (time.time() - t0) / 60, "machine": machine_record(), "episodes": rows}


def main() -> int:
    from guardvla.precision import machine_record

    from guardvla.envs.libero.tasks import suite_tasks
    from guardvla.io import atomic_write_json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suites", default="spatial,object")
    ap.add_argument("--inits", type=int, default=50)
    ap.add_argument("--tasks", default="0-9", help="task indices: a range a-b or a comma list")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "libero_experts.json"))
    ap.add_argument("--merge", nargs="*", default=[], metavar="FILE",
                    help="first take the tasks of these reports (shards run in parallel with their own --out)")
    args = ap.parse_args()
    a, sep, b = args.tasks.partition("-")
    idx = list(range(int(a), int(b) + 1)) if sep else [int(x) for x in args.tasks.split(",")]
    out = Path(args.out)
    rec = json.loads(out.read_text()) if out.is_file() else {}
    per_task, merged = rec.get("per_task", {}), rec.get("merged_from", [])
    for f in args.merge:
        shard = json.loads(Path(f).read_text())
        if shard.get("benchmark") != "libero_experts":
            raise SystemExit(f"--merge {f}: not a libero_experts report")
        new = {t: r for t, r in shard["per_task"].items() if r["inits"] > per_task.get(t, {}).get("inits", -1)}
        per_task.update(new)
        merged.append({"command": shard["command"], "tasks": sorted(new)})

    def write() -> None:
        overall, measured = {}, {}
        for s in sorted({t.rsplit("-", 1)[0] for t in per_task}):
            done = [r for t, r in per_task.items() if t.rsplit("-", 1)[0] == s]
            overall[s] = float(np.mean([e["success"] for r in done for e in r["episodes"]]))
            measured[s] = {"tasks": len(done), "of": len(suite_tasks(s)), "episodes": sum(r["inits"] for r in done)}
        atomic_write_json(out, {"benchmark": "libero_experts",
                                "command": " ".join(["python benchmarks/libero_experts.py", *sys.argv[1:]]),
                                "overall": overall, "measured": measured,  # a stopped run: the tasks so far
                                "machine": machine_record(),
                                **({"merged_from": merged} if merged else {}), "per_task": per_task})

    if args.merge:
        write()
    for suite in args.suites.split(","):
        for task in [suite_tasks(suite)[i] for i in idx]:
            if task in per_task and per_task[task]["inits"] >= args.inits:
                continue
            per_task[task] = run_task(task, args.inits)
            write()
            print(f"[{task}] {per_task[task]['success_rate']:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
