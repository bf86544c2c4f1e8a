"""``guardvla attack``: apply one post-release attack to a checkpoint (docs/robustness.md)."""

from __future__ import annotations

import json
from pathlib import Path


def cmd_attack(args) -> None:
    from guardvla.attacks import AttackContext, attack_config, available_attacks, create_attack, run_attack

    if args.list:
        for name in available_attacks():
            print(f"{name:12s} {json.dumps(attack_config(name).to_dict())}")
        return
    if not (args.kind and args.checkpoint and args.out):
        from guardvla.config import GuardVLAError

        raise GuardVLAError("attack needs --kind, --checkpoint and --out (or --list)")
    attack = create_attack(args.kind, attack_config(args.kind, args.options))
    rec = run_attack(attack, Path(args.checkpoint), Path(args.out), AttackContext(progress=not args.no_progress))
    print(json.dumps(rec, indent=2))


def add_parser(sub) -> None:
    s = sub.add_parser("attack", help="apply a post-release attack (quantize, prune, noise, ...) to a checkpoint")
    s.add_argument("--kind", default=None, help="the attack (--list shows them with their default options)")
    s.add_argument("--checkpoint", default=None, help="the model to attack (a checkpoint folder)")
    s.add_argument("--out", default=None, help="folder for the attacked model (final/) and attack.json")
    s.add_argument("--option", dest="options", action="append", default=[], metavar="FIELD=VALUE",
                   help="an attack config field, e.g. --option bits=8")
    s.add_argument("--list", action="store_true", help="list the attacks")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(fn=cmd_attack)
