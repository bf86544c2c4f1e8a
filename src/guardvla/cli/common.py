"""Arguments every subcommand shares: a preset and ``--set section.field=value`` overrides."""

from __future__ import annotations

import argparse

from guardvla.config import apply_overrides
from guardvla.configs import RunConfig
from guardvla.presets import PRESETS, get_preset


def add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="default", help=f"named run config ({', '.join(PRESETS)})")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set train.steps=100 --set env.tasks=drawer-close,reach")
    p.add_argument("--name", default=None, help="run name (output folder under output_dir); default: the preset's")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def resolve(args: argparse.Namespace) -> RunConfig:
    cfg = apply_overrides(get_preset(args.preset), args.overrides)
    if args.name:
        cfg = apply_overrides(cfg, [f"name={args.name}"])
    return cfg
