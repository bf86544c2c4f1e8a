"""The whole method on a user's own LeRobot data set: the preset's demonstrations written as LeRobot v3.0 with AV1
video, imported back, and the main job run on the import.

    python benchmarks/own_data.py [--preset quick] [--version v3.0|v2.1] [--codec libsvtav1|libx264]

The study is guardvla.experiments.own_data (resumable: the export, the import and every stage of the main job are
reused when there). Writes every model's decision and exact p-value, each stage's minutes, the frame difference
the video round trip left and the machine to benchmarks/results/own_data.json.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    from guardvla.config import GuardVLAError
    from guardvla.experiments import own_data as O
    from guardvla.io import atomic_write_json
    from guardvla.run.presets import get_preset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--version", default="v3.0", choices=("v3.0", "v2.1"))
    ap.add_argument("--codec", default="libsvtav1")
    ap.add_argument("--work", default="runs/own-data", help="folder for the LeRobot data set and its import")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "own_data.json"))
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    try:
        rec = O.run(get_preset(args.preset), Path(args.work), args.version, args.codec, progress=not args.no_progress,
                    command=" ".join(["python benchmarks/own_data.py", *sys.argv[1:]]))
    except GuardVLAError as e:
        print(f"own_data.py: {e}", file=sys.stderr)
        return 2
    atomic_write_json(Path(args.out), rec)
    print(O.table(rec))
    return 0


if __name__ == "__main__":
    sys.exit(main())
