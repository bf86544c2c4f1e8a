"""Robustness benchmark: post-release attacks on the protected model, each verified with the owner's key.

    python benchmarks/robustness.py [--preset paper] [--rows none,quantize-int4,...] [--seeds 3]
                                    [--option ROW:FIELD=VALUE ...] [--link-from RUN] [--key-variant LABEL]
                                    [--no-cover] [--rerun] [--out FILE] [--plot-only]

The study is guardvla.experiments.robustness (its docstring says what a row measures, how rows are kept across
calls and machines, and where the attacked models live). It writes --out (default
benchmarks/results/robustness.json) after every row, and the figure of the fine-tuning curves: for a report
under benchmarks/results, docs/img/<its stem>_curves.png; elsewhere, beside the report. A report holds one run:
another --preset needs another --out, e.g. ``--preset causal --out benchmarks/results/robustness_causal.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
ROOT = Path(__file__).parent.parent


def figure_path(out: Path) -> Path:
    """docs/img/<stem>_curves.png for a committed report, else the report's name with .png."""
    if out.resolve().parent == RESULTS.resolve():
        return ROOT / "docs" / "img" / f"{out.stem}_curves.png"
    return out.with_suffix(".png")


def main() -> int:
    from guardvla.cli.common import add_run_args, resolve
    from guardvla.experiments import robustness as R

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(p, default_preset="paper")
    p.add_argument("--rows", default=",".join(R.DEFAULT_ROWS), help="comma-separated rows of ROWS")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--option", dest="row_options", action="append", default=[], metavar="ROW:FIELD=VALUE",
                   help="change one attack option of a row, e.g. finetune-same:recipe.steps=200")
    p.add_argument("--out", default=str(RESULTS / "robustness.json"))
    p.add_argument("--plot-only", action="store_true", help="redraw the curves figure from --out and stop")
    p.add_argument("--link-from", metavar="RUN", help="link the trained models of runs/RUN (the same recipe) first")
    p.add_argument("--key-variant", choices=sorted(R.KEY_VARIANTS), default="",
                   help="verify every row under this KEY_VARIANTS key instead of the main one (another --out)")
    p.add_argument("--rerun", action="store_true",
                   help="measure every row again, also those --out holds under the same key, options and seeds")
    p.add_argument("--no-cover", action="store_true",
                   help="skip the covering calibrations (COVER: 1000-step fine-tunes of the null models), e.g. for "
                        "keys that decide by the exact p-value, which needs no null model")
    args = p.parse_args()
    out = Path(args.out)
    if args.plot_only:
        if not out.is_file():
            raise SystemExit(f"--plot-only: {out} does not exist")
        R.draw(json.loads(out.read_text()), out, figure_path(out), ROOT)
        return 0
    if args.seeds < 1:
        raise SystemExit("--seeds must be >= 1")
    report = R.run(resolve(args), out, [r for r in args.rows.split(",") if r], args.seeds, args.row_options,
                   args.key_variant, args.rerun, {} if args.no_cover else None, args.link_from,
                   command="python benchmarks/robustness.py " + " ".join(sys.argv[1:]),
                   progress=not args.no_progress, log=lambda line: print(line, flush=True))
    R.draw(report, out, figure_path(out), ROOT)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from guardvla.config import GuardVLAError

    try:
        sys.exit(main())
    except GuardVLAError as e:
        raise SystemExit(f"robustness.py: {e}") from None
