"""``guardvla carriers list|show|apply``: the watermark carriers."""

from __future__ import annotations

import json
from pathlib import Path

from guardvla import constants as K
from guardvla.carriers import available_carriers, carrier_class, carrier_config, create_carrier
from guardvla.carriers.materialize import apply_to_dataset
from guardvla.carriers.preview import preview, save_png
from guardvla.carriers.secrets import eligible_noise_secrets, parse_message
from guardvla.carriers.stegastamp.train import train_stegastamp
from guardvla.carriers.transform import SecretTransform
from guardvla.config import ConfigError, GuardVLAError, apply_overrides
from guardvla.data import format as F
from guardvla.run.presets import PAPER_SECRET


def _carrier(args):
    cfg = apply_overrides(carrier_config(args.carrier), args.overrides)
    return create_carrier(args.carrier, cfg)


def cmd_list(args) -> None:
    for name in available_carriers():
        cfg = carrier_config(name)
        try:
            create_carrier(name, cfg)
            status = "ready"
        except ConfigError as e:  # an optional extra or trained weights missing
            status = f"unavailable: {e}"
        decoder = "yes" if carrier_class(name).has_decoder else "no"
        print(f"{name:16s} decoder={decoder:3s} {json.dumps(cfg.to_dict())}  [{status}]")


def cmd_show(args) -> None:
    carrier = _carrier(args)
    eps = F.list_episodes(args.dataset)
    if not eps:
        raise GuardVLAError(f"no episodes in {args.dataset}")
    ep = F.read_episode(eps[min(args.episode, len(eps) - 1)])
    frame = ep[args.view][min(args.step, len(ep[args.view]) - 1)]
    save_png(Path(args.out), preview(carrier, frame, args.secret, args.amplify), scale=args.scale)
    print(args.out)


def cmd_apply(args) -> None:
    carrier = _carrier(args)
    owner = parse_message(args.secret, carrier.cfg.message_bits)
    sim = getattr(carrier, "similarity", None)
    pool = eligible_noise_secrets(owner, args.min_hamming, sim, args.max_similarity) if args.mode == "noise" else []
    views = tuple(args.views.split(","))
    t = SecretTransform(carrier, args.mode, owner, pool, views)
    out = apply_to_dataset(Path(args.dataset), Path(args.out), t, seed=args.seed, progress=not args.no_progress,
                           record={"carrier": carrier.name, "carrier_config": carrier.cfg.to_dict(),
                                   "secret": args.secret, "views": list(views),
                                   "noise_pool": ["".join(map(str, m)) for m in pool]})
    print(out)


def cmd_train_stegastamp(args) -> None:
    report = train_stegastamp(Path(args.dataset), Path(args.out), bits=args.bits, steps=args.steps,
                              batch_size=args.batch_size, crop=args.crop, max_minutes=args.max_minutes,
                              target_psnr=args.target_psnr, seed=args.seed, progress=not args.no_progress)
    print(json.dumps(report, indent=2))


def add_parser(sub) -> None:
    p = sub.add_parser("carriers", help="watermark carriers: list, show a frame, write a watermarked dataset copy")
    cs = p.add_subparsers(dest="carriers_command", required=True)
    s = cs.add_parser("list", help="the registered carriers and their default configs")
    s.set_defaults(fn=cmd_list)

    def common(s):
        s.add_argument("--carrier", default="stego-residual")
        s.add_argument("--secret", default=PAPER_SECRET, help="the message to embed (default: the paper's public "
                       "example; a run's own secret is in <run>/owner-secrets.json)")
        s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="carrier config field, e.g. --set amplitude=3")
        s.add_argument("--dataset", required=True, help="episode dataset folder")
        s.add_argument("--out", required=True)

    s = cs.add_parser("show", help="PNG of a frame before and after embedding, and the amplified residual")
    common(s)
    s.add_argument("--view", default=K.THIRD_PERSON, choices=K.IMAGE_KEYS)
    s.add_argument("--episode", type=int, default=0)
    s.add_argument("--step", type=int, default=0)
    s.add_argument("--amplify", type=float, default=20.0)
    s.add_argument("--scale", type=int, default=2)
    s.set_defaults(fn=cmd_show)

    s = cs.add_parser("apply", help="write a watermarked (owner) or noise copy of a dataset")
    common(s)
    s.add_argument("--mode", choices=("owner", "noise"), default="owner")
    s.add_argument("--views", default=",".join(K.IMAGE_KEYS))
    s.add_argument("--min-hamming", type=int, default=1)
    s.add_argument("--max-similarity", type=float, default=1.0)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(fn=cmd_apply)

    s = cs.add_parser("train-stegastamp", help="train the learned stegastamp encoder/decoder on dataset frames")
    s.add_argument("--dataset", required=True)
    s.add_argument("--out", required=True)
    s.add_argument("--bits", type=int, default=6)
    s.add_argument("--steps", type=int, default=3000)
    s.add_argument("--batch-size", type=int, default=32)
    s.add_argument("--crop", type=int, default=64)
    s.add_argument("--target-psnr", type=float, default=36.0)
    s.add_argument("--max-minutes", type=float, default=0.0)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(fn=cmd_train_stegastamp)

