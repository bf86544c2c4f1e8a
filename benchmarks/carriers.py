"""Carrier benchmark: fidelity, robustness and speed on rendered frames of the embedded suite.

    python benchmarks/carriers.py [--sizes 96,128,224] [--frames 48]

For each carrier and frame size: PSNR, SSIM, bit accuracy (clean, JPEG q75, resize 0.9 and back) where a decoder
exists, and milliseconds per image. Frames are both views of the default suite's tasks along scripted-expert
trajectories. Writes benchmarks/results/carriers.json and docs/img/carrier_<name>.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]


def render_frames(size: int, n: int, tasks) -> "np.ndarray":
    import numpy as np

    from guardvla import constants as K
    from guardvla.envs import make_env

    per_task = max(1, n // (2 * len(tasks)))
    out = []
    for task in tasks:
        with make_env("metaworld", task, image_size=size, init_seed=500) as env:
            for i in range(per_task):
                obs = env.reset(i)
                for _ in range(5 + 7 * i):  # frames from different phases of the motion
                    obs = env.step(env.expert_action()).obs
                out += [obs[K.THIRD_PERSON], obs[K.WRIST]]
    return np.stack(out)


def main() -> int:
    from guardvla.precision import machine_record

    import numpy as np
    import torch

    from guardvla.carriers import available_carriers, create_carrier
    from guardvla.carriers import metrics as M
    from guardvla.carriers.preview import preview, save_png
    from guardvla.carriers.secrets import parse_message
    from guardvla.run.presets import PAPER_SECRET as OWNER_SECRET  # the paper's example message
    from guardvla.config import ConfigError
    from guardvla.runconfig import DEFAULT_SUITE
    from guardvla.io import atomic_write_json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="96,128,224")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--slow-frames", type=int, default=16, help="frames for carriers slower than 100 ms/image")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "carriers.json"))
    ap.add_argument("--stegastamp-weights", default="", help="trained stegastamp folder to include it")
    ap.add_argument("--only", default="", help="comma-separated carriers (default: all)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    sizes = [int(s) for s in args.sizes.split(",")]
    msg = parse_message(OWNER_SECRET, 6)
    rows, skipped = [], {}
    for size in sizes:
        frames = render_frames(size, args.frames, DEFAULT_SUITE)
        names = args.only.split(",") if args.only else available_carriers()
        for name in names:
            try:
                fields = {"weights": args.stegastamp_weights} if name == "stegastamp" and args.stegastamp_weights else {}
                c = create_carrier(name, **fields)
            except ConfigError as e:  # optional extra missing
                skipped[name] = str(e)
                continue
            c.embed(frames[:1], msg)  # warm-up (model loading, caches)
            t0 = time.time()
            probe = c.embed(frames[:2], msg)
            slow = (time.time() - t0) / 2 > 0.1
            fr = frames[: args.slow_frames] if slow else frames
            t0 = time.time()
            marked = c.embed(fr, msg)
            ms = (time.time() - t0) / len(fr) * 1000
            row = {"carrier": name, "size": size, "frames": len(fr), "psnr_db": M.psnr(fr, marked),
                   "ssim": M.ssim(fr, marked), "bit_acc_clean": None, "bit_acc_jpeg75": None, "bit_acc_resize": None,
                   "ms_per_image": ms}
            if c.has_decoder:
                row["bit_acc_clean"] = M.bit_accuracy(c.decode(marked), msg)
                row["bit_acc_jpeg75"] = M.bit_accuracy(c.decode(M.jpeg(marked, 75)), msg)
                row["bit_acc_resize"] = M.bit_accuracy(c.decode(M.resize_back(marked, 0.9)), msg)
                row["bit_acc_unmarked"] = M.bit_accuracy(c.decode(fr), msg)
            rows.append(row)
            print(json.dumps(row), flush=True)
            if size == 128:
                amp = 20.0 if name != "warp" else 4.0
                save_png(ROOT / "docs" / "img" / f"carrier_{name}.png", preview(c, frames[0], OWNER_SECRET, amp), 2)
            del probe
    out = Path(args.out)
    command = "python benchmarks/carriers.py " + " ".join(sys.argv[1:])
    commands = [command]
    if args.only and out.is_file():  # merge: replace only the rows of the carriers measured now
        old = json.loads(out.read_text())
        rows = [r for r in old["rows"] if r["carrier"] not in names] + rows
        skipped = {**{k: v for k, v in old.get("skipped", {}).items() if k not in names}, **skipped}
        commands = [c for c in old.get("commands", [old["command"]]) if c != command] + [command]
    atomic_write_json(out, {"benchmark": "carriers", "command": commands[0], "commands": commands,
                            "secret": OWNER_SECRET, "rows": rows, "skipped": skipped, "threads": 1,
                            "tasks": list(DEFAULT_SUITE), "machine": machine_record()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
