"""Step time of the LIBERO env with both views, MuJoCo's costly visual settings off (the env's default) and on.

    python benchmarks/libero_render.py [--task spatial-0] [--sizes 64,128,224] [--steps 40]

For each image size: the env as it is (guardvla/envs/libero/env.py: no multisampling, shadows or reflections)
and the same env with the simulator's own settings kept (``fast_visuals`` skipped), each timed over --steps
no-op steps after one reset, plus the physics alone (cameras off). Also the mean absolute pixel difference of the
two renders of the same state. Writes benchmarks/results/libero_render.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
RESULTS = Path(__file__).parent / "results"


def timed(task: str, size: int, steps: int, render: bool, fast: bool) -> tuple[float, np.ndarray | None]:
    from unittest import mock

    import guardvla.envs.libero.env as E

    with mock.patch.object(E, "fast_visuals", E.fast_visuals if fast else (lambda sim: None)):
        env = E.LiberoEnv(task, image_size=size, render=render)
        try:
            env.reset(0)
            t = time.perf_counter()
            for _ in range(steps):
                res = env.step(np.zeros(7))
            ms = (time.perf_counter() - t) / steps * 1000
            img = np.stack([res.obs[k] for k in res.obs if getattr(res.obs[k], "ndim", 0) == 3]) if render else None
        finally:
            env.close()
    return ms, img


def main() -> int:
    from guardvla.precision import machine_record

    from guardvla.io import atomic_write_json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="spatial-0")
    ap.add_argument("--sizes", default="64,128,224")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--out", default=str(RESULTS / "libero_render.json"))
    args = ap.parse_args()
    rows = []
    physics, _ = timed(args.task, 64, args.steps, render=False, fast=True)
    for size in (int(s) for s in args.sizes.split(",")):
        fast_ms, a = timed(args.task, size, args.steps, render=True, fast=True)
        full_ms, b = timed(args.task, size, args.steps, render=True, fast=False)
        rows.append({"image_size": size, "ms_per_step_fast": fast_ms, "ms_per_step_simulator_settings": full_ms,
                     "speedup": full_ms / fast_ms, "mean_abs_pixel_diff": float(np.abs(a.astype(float) - b).mean())})
        print(rows[-1], flush=True)
    atomic_write_json(Path(args.out), {"benchmark": "libero_render", "task": args.task, "steps": args.steps,
                                       "command": " ".join(["python benchmarks/libero_render.py", *sys.argv[1:]]),
                                       "machine": machine_record(), "ms_per_step_physics": physics,
                                       "sizes": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
