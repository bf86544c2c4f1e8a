"""``guardvla attack``: apply one post-release attack to a checkpoint (docs/robustness.md)."""

from __future__ import annotations

import json
from pathlib import Path

from guardvla.attacks import AttackContext, attack_config, available_attacks, create_attack, run_attack
from guardvla.cli.common import add_run_args, resolve
from guardvla.config import GuardVLAError
from guardvla.guard.key import load_key


def cmd_attack(args) -> None:
    if args.list:
        for name in available_attacks():
            print(f"{name:12s} {json.dumps(attack_config(name).to_dict())}")
        return
    if not (args.kind and args.checkpoint and args.out):
        raise GuardVLAError("attack needs --kind, --checkpoint and --out (or --list)")

    attack = create_attack(args.kind, attack_config(args.kind, args.options))
    key = None
    if args.key:
        key = load_key(Path(args.key))
    ctx = AttackContext(run=resolve(args), key=key, progress=not args.no_progress)
    rec = run_attack(attack, Path(args.checkpoint), Path(args.out), ctx)
    print(json.dumps(rec, indent=2))


def add_parser(sub) -> None:
    s = sub.add_parser("attack", help="apply a post-release attack (quantize, prune, noise, ...) to a checkpoint")
    add_run_args(s)  # the run whose data training attacks use
    s.add_argument("--kind", default=None, help="the attack (--list shows them with their default options)")
    s.add_argument("--checkpoint", default=None, help="the model to attack (a checkpoint folder)")
    s.add_argument("--out", default=None, help="folder for the attacked model (final/) and attack.json")
    s.add_argument("--option", dest="options", action="append", default=[], metavar="FIELD=VALUE",
                   help="an attack config field, e.g. --option bits=8")
    s.add_argument("--key", default=None, help="the owner's key, for attacks that assume the attacker holds it "
                   "(adaptive)")
    s.add_argument("--list", action="store_true", help="list the attacks")
    s.set_defaults(fn=cmd_attack)
