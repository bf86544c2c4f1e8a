"""Arguments every subcommand shares: a preset and ``--set section.field=value`` overrides."""

from __future__ import annotations

import argparse
from pathlib import Path

from guardvla.config import apply_overrides
from guardvla.runconfig import RunConfig
from guardvla.run.ownership import resolve_secrets
from guardvla.run.presets import ENV_PRESETS, PRESETS, get_preset


def add_run_args(p: argparse.ArgumentParser, default_preset: str = "default") -> None:
    """``default_preset``: the preset without --preset (benchmarks of the paper's recipe pass 'paper')."""
    p.add_argument("--preset", default=None,
                   help=f"named run config ({', '.join(PRESETS)}; default: {default_preset})")
    p.set_defaults(default_preset=default_preset)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set train.steps=100 --set env.tasks=drawer-close,reach")
    p.add_argument("--name", default=None, help="run name (output folder under output_dir); default: the preset's")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def add_env_args(p: argparse.ArgumentParser) -> None:
    """--env (the env's preset when --preset is not given), --tasks and --trials shortcuts."""

    p.add_argument("--env", default=None, choices=tuple(ENV_PRESETS),
                   help="simulator: its preset (" + ", ".join(f"{k}: {v}" for k, v in ENV_PRESETS.items())
                   + ") unless --preset is given")
    p.add_argument("--tasks", default=None, help="comma-separated tasks (env.tasks), e.g. spatial-0,spatial-1")
    p.add_argument("--trials", type=int, default=None,
                   help="rollouts per task for SR and trigger queries (guard.verify and eval episodes_per_task)")


def add_data_args(p: argparse.ArgumentParser) -> None:
    """--dataset (data.path: the user's dataset instead of the suite's generated demonstrations) and --init
    (guard.init: the common starting checkpoint of every model the method trains)."""
    p.add_argument("--dataset", default=None, metavar="DIR",
                   help="dataset folder to protect on (guardvla data-import); its tasks are the run's env.tasks")
    p.add_argument("--init", default=None, metavar="CHECKPOINT",
                   help="starting checkpoint of every model trained (guard.init: a folder, base, task, scratch)")
    p.set_defaults(data_shortcuts=True)


INIT_NAMES = ("task", "shipped", "base", "scratch")


def given(args: argparse.Namespace, field: str, flag: str) -> bool:
    """Whether the command line sets the config ``field`` (its shortcut ``flag`` or a --set of it)."""
    return bool(getattr(args, flag, None)) or any(o.split("=", 1)[0].strip() == field for o in args.overrides)


def resolve(args: argparse.Namespace) -> RunConfig:
    preset = args.preset
    shortcuts = []
    if getattr(args, "env", None):
        preset = preset if preset is not None else ENV_PRESETS[args.env]
        shortcuts.append(f"env.backend={args.env}")
    if getattr(args, "tasks", None):
        shortcuts.append(f"env.tasks={args.tasks}")
    if getattr(args, "trials", None):
        shortcuts += [f"guard.verify.episodes_per_task={args.trials}", f"eval.episodes_per_task={args.trials}"]
    if getattr(args, "data_shortcuts", False):  # folders made absolute: a run's record must not depend on the cwd
        shortcuts += [f"data.path={Path(args.dataset).resolve()}"] if args.dataset else []
        init = args.init if args.init in INIT_NAMES or not args.init else str(Path(args.init).resolve())
        shortcuts += [f"guard.init={init}"] if init else []
    fallback = getattr(args, "default_preset", "default")
    cfg = apply_overrides(get_preset(preset if preset is not None else fallback), shortcuts + args.overrides)
    if args.name:
        cfg = apply_overrides(cfg, [f"name={args.name}"])
    return resolve_secrets(cfg)
