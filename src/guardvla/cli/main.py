"""``guardvla``: one command, subcommands for each stage. User errors print one line and exit 2."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from guardvla.cli import attack, audit, carriers, guard
from guardvla.cli.common import add_run_args, resolve
from guardvla.config import ConfigError, GuardVLAError
from guardvla.data.lerobot import COLUMNS, env_task_names, import_lerobot, libero_task_names
from guardvla.data.lerobot_export import export_lerobot
from guardvla.evaluation.rollout import evaluate
from guardvla.io import atomic_write_json
from guardvla.models.base import read_checkpoint_meta
from guardvla.run.layout import RunLayout
from guardvla.run.pipeline import base_env_data, ensure_base, ensure_dataset, finetune, run_benign
from guardvla.run.presets import PRESETS, get_preset


def _print(obj) -> None:
    print(json.dumps(obj, indent=2))


def cmd_presets(args) -> None:
    if args.show:
        _print(get_preset(args.show).to_dict())
        return
    for name in PRESETS:
        print(name)


def cmd_data(args) -> None:
    cfg = resolve(args)
    env, data = base_env_data(cfg) if args.base else (cfg.env, cfg.data)
    root = ensure_dataset(cfg, env, data, progress=not args.no_progress)
    print(root)


def cmd_data_import(args) -> None:
    columns = {}
    for item in args.map:
        field, sep, col = item.partition("=")
        if not sep or field not in COLUMNS or not col:
            raise GuardVLAError(f"--map {item!r}: expected FIELD=COLUMN with FIELD one of {', '.join(COLUMNS)}")
        columns[field] = col
    if args.suite and args.tasks:
        raise GuardVLAError("--suite and --tasks both name the tasks: give one")
    names = (libero_task_names(args.suite) if args.suite else
             env_task_names(args.backend, args.tasks.split(",")) if args.tasks else None)
    out = import_lerobot(args.source, args.out, image_size=args.image_size, backend=args.backend, task_names=names,
                         columns=columns, rotate180=args.rotate180, max_episodes=args.max_episodes,
                         state_map=args.state_map, action_map=args.action_map,
                         task_order=args.tasks.split(",") if args.tasks else ())
    print(out)


def cmd_data_export(args) -> None:
    print(export_lerobot(args.dataset, args.out, version=args.version, video=not args.images, codec=args.codec,
                         max_episodes=args.max_episodes))


def cmd_base(args) -> None:
    path, record = ensure_base(resolve(args), progress=not args.no_progress, use_shipped=not args.retrain)
    _print(record)


def cmd_train(args) -> None:
    cfg = resolve(args)
    dataset = Path(args.dataset) if args.dataset else ensure_dataset(cfg, progress=not args.no_progress)
    if args.init:
        init = Path(args.init)
    elif args.from_scratch:
        init = None
    else:
        init, _ = ensure_base(cfg, progress=not args.no_progress)
    cfg.save(RunLayout.of(cfg).config)
    res = finetune(cfg, args.variant, init, dataset, progress=not args.no_progress)
    _print({"checkpoint": str(res.checkpoint), "steps": res.steps, "minutes": res.minutes,
            "steps_per_second": res.steps_per_second, "final_loss": res.final_loss})


def cmd_eval(args) -> None:
    cfg = resolve(args)
    if not args.expert:
        if not args.checkpoint:
            raise GuardVLAError("give --checkpoint CKPT or --expert")
        read_checkpoint_meta(args.checkpoint)  # a clear error before workers start
    res = evaluate(None if args.expert else Path(args.checkpoint), cfg.env.backend, cfg.env.tasks, cfg.eval,
                   cfg.env.image_size, expert=args.expert, video_dir=Path(args.videos) if args.videos else None,
                   progress=not args.no_progress)
    if args.out:
        atomic_write_json(Path(args.out), res)
    _print(res)


def cmd_benign(args) -> None:
    report = run_benign(resolve(args), progress=not args.no_progress)
    _print(report)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="guardvla", description="GuardVLA: ownership verification for VLA policies")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("presets", help="list the named run configs (or --show NAME)")
    s.add_argument("--show", default=None)
    s.set_defaults(fn=cmd_presets)

    s = sub.add_parser("data", help="generate the expert demonstrations of the preset's suite (resumable)")
    add_run_args(s)
    s.add_argument("--base", action="store_true", help="the base model's pretraining suite instead")
    s.set_defaults(fn=cmd_data)

    s = sub.add_parser("data-import", help="convert a LeRobot-format data set (e.g. the LIBERO parquet release) "
                                           "into the episode dataset format (resumable); train on it with --dataset")
    s.add_argument("source", help="the LeRobot data set folder (meta/info.json, data/)")
    s.add_argument("--out", required=True, help="the dataset folder to write")
    s.add_argument("--image-size", type=int, default=224)
    s.add_argument("--suite", default=None, help="LIBERO suite: name the tasks spatial-0.. by their instruction "
                                                 "(needs the libero extra), so the data evaluate in the LIBERO env")
    s.add_argument("--map", action="append", default=[], metavar="FIELD=COLUMN",
                   help="the column of a field (image_third, image_wrist, state, action) when not the usual name")
    s.add_argument("--backend", default="libero", help="the env the data evaluate in (libero, metaworld)")
    s.add_argument("--tasks", default=None, metavar="T1,T2,...",
                   help="name the tasks by the env's own tasks of the same instruction (e.g. the preset's env.tasks)")
    s.add_argument("--state-map", default=None, metavar="TERMS",
                   help="the 4-D proprio (x, y, z, gripper) from the state: an index i, a difference i-j or a "
                        "constant =v per value (default: LIBERO's 8-D state 0,1,2,6-7; a 4-D state as it is)")
    s.add_argument("--action-map", default=None, metavar="TERMS", help="the 7-D action from the action, likewise")
    s.add_argument("--rotate180", action="store_true", help="turn images by 180 degrees (raw LIBERO renders)")
    s.add_argument("--max-episodes", type=int, default=None)
    s.set_defaults(fn=cmd_data_import)

    s = sub.add_parser("data-export", help="write an episode dataset as a LeRobot data set (v3.0 or v2.1, video "
                                           "or embedded images), e.g. to train on it with LeRobot or openpi")
    s.add_argument("dataset", help="the dataset folder (guardvla data)")
    s.add_argument("--out", required=True, help="the LeRobot data set folder to write")
    s.add_argument("--version", default="v3.0", choices=("v3.0", "v2.1"))
    s.add_argument("--images", action="store_true", help="embed PNG images in the parquet files instead of mp4")
    s.add_argument("--codec", default="libsvtav1", help="video codec (LeRobot's default AV1 libsvtav1, or libx264)")
    s.add_argument("--max-episodes", type=int, default=None)
    s.set_defaults(fn=cmd_data_export)

    s = sub.add_parser("base", help="pretrain (or reuse) the base checkpoint on the base suite")
    add_run_args(s)
    s.add_argument("--retrain", action="store_true",
                   help="train it in the cache even when a matching base checkpoint ships with the package")
    s.set_defaults(fn=cmd_base)

    s = sub.add_parser("train", help="fine-tune a VLA on the suite's demonstrations (resumable)")
    add_run_args(s)
    s.add_argument("--variant", default="clean", help="output sub-folder of the run")
    s.add_argument("--dataset", default=None, help="dataset folder (default: the preset's, generated if missing)")
    s.add_argument("--init", default=None, help="checkpoint to start from (default: the base checkpoint)")
    s.add_argument("--from-scratch", action="store_true", help="random initialisation instead of the base")
    s.set_defaults(fn=cmd_train)

    s = sub.add_parser("eval", help="success rate of a checkpoint (or the expert) in simulator rollouts")
    add_run_args(s)
    s.add_argument("--checkpoint", default=None)
    s.add_argument("--expert", action="store_true", help="evaluate the scripted expert instead")
    s.add_argument("--out", default=None, help="write the result JSON here")
    s.add_argument("--videos", default=None, help="folder for rollout GIFs (eval.videos per task)")
    s.set_defaults(fn=cmd_eval)

    carriers.add_parser(sub)

    s = sub.add_parser("benign", help="the embedded default end to end: demos, base, clean fine-tune, rollouts")
    add_run_args(s)
    s.set_defaults(fn=cmd_benign)

    guard.add_parsers(sub)
    attack.add_parser(sub)
    audit.add_parsers(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rc = args.fn(args)
    except (ConfigError, GuardVLAError, FileNotFoundError) as e:
        print(f"guardvla {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a path the system refuses (too long, not a folder, no permission): one line
        name = str(e.filename or "")
        shown = name if len(name) <= 80 else name[:40] + "..." + name[-20:]
        print(f"guardvla {args.command}: error: {e.strerror or type(e).__name__}"
              + (f": {shown}" if shown else ""), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"guardvla {args.command}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    return rc or 0


if __name__ == "__main__":
    sys.exit(main())
