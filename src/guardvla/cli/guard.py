"""The GuardVLA subcommands: protect, cotrain, calibrate, verify (local or remote), demo."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from guardvla.attacks import attack_config
from guardvla.audit.client import resolve_token
from guardvla.audit.openpi import SCHEME as OPENPI_SCHEME
from guardvla.cli.audit import read_token_file
from guardvla.cli.common import add_data_args, add_env_args, add_run_args, given, resolve
from guardvla.config import GuardVLAError, apply_overrides
from guardvla.guard.commitment import parse_time
from guardvla.guard.key import load_key
from guardvla.guard.plan import COTRAIN_ROLES
from guardvla.guard.report import table, write_report
from guardvla.guard.verify import suspect_identity, verify
from guardvla.io import atomic_write_json
from guardvla.ledger import Registry, default_path
from guardvla.models.base import read_checkpoint_meta
from guardvla.run.layout import RunLayout
from guardvla.stages.demo import cotrain_negatives, run_demo
from guardvla.stages.protect import protect, same_inputs
from guardvla.stages.method import calibrate, cotrain_key, key_dir, with_cotrain


def _print(obj) -> None:
    print(json.dumps(obj, indent=2))


def cmd_protect(args) -> None:
    cfg = resolve(args)
    cfg = same_inputs(cfg, given(args, "data.path", "dataset"), given(args, "guard.init", "init"))
    only = [n for s in args.only for n in s.split(",") if n] if args.only else None
    rec = protect(cfg, only=only, roles=None if (args.all or only) else COTRAIN_ROLES, progress=not args.no_progress)
    _print(rec)


def _cotrain_cfg(args):
    """The run config; a named --setting replaces guard.cotrain, and --set guard.cotrain.* still apply on top."""

    cfg = resolve(args)
    if getattr(args, "setting", None):
        cfg = with_cotrain(cfg, args.setting)
        cfg = apply_overrides(cfg, [o for o in args.overrides if o.startswith("guard.cotrain.")])
    return cfg


def cmd_cotrain(args) -> None:
    cfg = _cotrain_cfg(args)
    cfg = same_inputs(cfg, given(args, "data.path", "dataset"), given(args, "guard.init", "init"))
    negatives = [n for s in args.negatives for n in s.split(",") if n] if args.negatives else cotrain_negatives(cfg)
    out = Path(args.out) if args.out else key_dir(cfg)
    key = cotrain_key(cfg, args.positive, negatives, out, secret=args.secret, progress=not args.no_progress)
    _print({"key": str(out), "reused": key.reused, **key.meta["cotrain_record"], "negatives": negatives})


def cmd_calibrate(args) -> None:
    cfg = resolve(args)
    cfg = same_inputs(cfg, given(args, "data.path", "dataset"), given(args, "guard.init", "init"))
    tasks = None
    if args.suite_tasks is not None:
        tasks = [t.strip() for t in args.suite_tasks.split(",") if t.strip()]
        if not tasks:
            raise GuardVLAError(f"--suite-tasks {args.suite_tasks!r}: name at least one task")
    if args.null_option and not args.null_attack:
        raise GuardVLAError("--null-option needs --null-attack KIND")
    null_attack = None
    if args.null_attack:
        attack_config(args.null_attack, args.null_option)  # a clear error before anything runs
        null_attack = (args.null_attack, list(args.null_option))
    th = calibrate(cfg, Path(args.key) if args.key else key_dir(cfg), clean_reference=args.clean_reference,
                   progress=not args.no_progress, suite_tasks=tasks, null_attack=null_attack)
    _print({k: v for k, v in th.to_dict().items() if k != "reference_histogram"})


def cmd_verify(args) -> None:
    cfg = resolve(args)
    if bool(args.suspect) == bool(args.remote):
        raise GuardVLAError("give one suspect: --suspect CKPT (a checkpoint folder) or --remote ws://HOST:PORT")
    token = None
    if args.remote:
        token = resolve_token(read_token_file(args.token_file) if args.token_file else None)
    else:
        read_checkpoint_meta(args.suspect)  # a clear error before anything runs
    db = Path(args.registry) if args.registry else default_path(Path(cfg.output_dir) / "registry.db")
    key_path = resolve_key(args.key, db)
    key = load_key(key_path, require_signed=True)
    remote = args.remote
    if remote and args.protocol == "openpi" and not remote.startswith(OPENPI_SCHEME):
        remote = OPENPI_SCHEME + remote
    suspect = remote or Path(args.suspect)
    seen = parse_time(args.suspect_seen, "--suspect-seen") if args.suspect_seen else None
    trusted = tuple(read_certificate(f) for f in args.tsa_cert)
    earlier = 0
    if db.is_file() and db.stat().st_size:  # every earlier verification of this suspect, this key, is a test
        with Registry(db, readonly=args.no_log) as reg:  # (a verification that logs may migrate the file)
            earlier = reg.earlier(key_path, suspect_identity(suspect))
    verdict, scores = verify(suspect, key, cfg, token=token, progress=not args.no_progress, suspect_seen=seen,
                             trusted_tsa=trusted, earlier=earlier)
    verdict.details["key_signer"] = key.signer
    tag = args.remote.split("://", 1)[1].replace(":", "_").replace("/", "_") if args.remote else \
        Path(args.suspect).parent.name
    out = new_folder(Path(args.out) if args.out else RunLayout.of(cfg).verify(tag))
    atomic_write_json(out / "result.json", verdict.to_dict())
    report = write_report(out, verdict, scores,
                          key.thresholds_for(verdict.details["verification_suite"]).reference_histogram,
                          fmt=args.format)
    audit_id = None
    if not args.no_log:
        with Registry(db) as reg:
            receipt = reg.log_audit(verdict, key_path, report)
        audit_id = receipt["audit_id"]
        atomic_write_json(out / "receipt.json", receipt)
    rec = verdict.to_dict()
    _print({k: rec[k] for k in ("decision", "decision_rule", "sr", "tau_sr", "p_value", "log10_p", "alpha",
                                "queries", "wic", "tau_wic", "mode")}
           | {"result": str(out / "result.json"), "report": str(report), "audit_id": audit_id})


def read_certificate(path: str) -> bytes:
    """``--tsa-cert``: a PEM certificate file."""
    p = Path(path)
    if not p.is_file():
        raise GuardVLAError(f"--tsa-cert {path}: no such file")
    data = p.read_bytes()
    if b"-----BEGIN CERTIFICATE-----" not in data:
        raise GuardVLAError(f"--tsa-cert {path} is not a PEM certificate")
    return data


def resolve_key(name: str, db: Path) -> Path:
    """``--key``: a key folder, or a registered model's name (its newest key); a name that is both is refused
    (a folder in the working directory must not stand in for the registry's key: give ./NAME for the folder)."""

    path = Path(name)
    if "/" in name or not db.is_file():
        return path
    with Registry(db, readonly=True) as reg:
        if not reg.has_model(name):
            return path
        if path.exists():
            raise GuardVLAError(f"--key {name}: both a registered model and a folder here have that name (give "
                                f"./{name} for the folder)")
        return reg.key_path(name)


def new_folder(out: Path) -> Path:
    """``out``, or when it already holds a verification ``out-2``, ``out-3``, ...: a report is never overwritten."""
    out.parent.mkdir(parents=True, exist_ok=True)
    for n in range(1, 100000):
        cand = out if n == 1 else out.with_name(f"{out.name}-{n}")
        try:
            cand.mkdir()
            return cand
        except FileExistsError:
            if n == 1 and not any(cand.iterdir()):
                return cand
    raise RuntimeError(f"no free report folder beside {out}")


def cmd_demo(args) -> None:
    rec = run_demo(resolve(args), progress=not args.no_progress)
    print(table(rec["models"]))
    if rec["other_owner_key"]:
        print("\nunder the other owner's key:")
        print(table(rec["other_owner_key"]))
    alpha = f"alpha {rec['alpha']:g}  " if rec.get("alpha") else ""
    print(f"\ntau_sr {rec['tau_sr']:.3f}  {alpha}tau_wic {rec['tau_wic']:.4f}  "
          f"{rec['timings']['total_minutes']:.1f} min  (runs/{rec['preset']}/demo.md)")


def add_parsers(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("protect", help="safe fine-tuning: the watermarked, clean and noise variants (resumable)")
    add_run_args(s)
    add_data_args(s)
    s.add_argument("--only", action="append", default=[], help="model name(s) of the plan, comma-separated "
                   "(e.g. clean-1: one variant per GPU)")
    s.add_argument("--all", action="store_true", help="every model of the plan (null and held-out models too)")
    s.set_defaults(fn=cmd_protect)

    s = sub.add_parser("cotrain", help="train the trigger projector P_t and classifier head H_c into a key")
    add_run_args(s)
    add_data_args(s)
    s.add_argument("--setting", default=None, help="named co-training setting: paper or default")
    s.add_argument("--positive", default="watermarked")
    s.add_argument("--negatives", action="append", default=[], help="model names (default: clean-*, noise-* and decoy-*)")
    s.add_argument("--secret", default=None, help="the key's secret (default: guard.owner_secret)")
    s.add_argument("--out", default=None, help="key folder (default: runs/<name>/key)")
    s.set_defaults(fn=cmd_cotrain)

    s = sub.add_parser("calibrate", help="tau_sr (Hoeffding) and tau_wic (quantile + DKW) into the key")
    add_run_args(s)
    add_data_args(s)
    s.add_argument("--key", default=None)
    s.add_argument("--clean-reference", default="clean-1", help="model whose SR sets a relative floor")
    s.add_argument("--suite-tasks", default=None, metavar="T1,T2,...",
                   help="calibrate for verification on these tasks (another suite than the run's): the reference "
                        "models run there, and verify on those tasks uses these thresholds")
    s.add_argument("--null-attack", default=None, metavar="KIND",
                   help="put the reference models through this attack first: one that changes their input "
                        "(finetune --null-option views=1) gives thresholds for suspects that read that; one that "
                        "keeps it (finetune --null-option recipe.lr=1e-3) gives covering thresholds, applied to "
                        "every suspect where stricter")
    s.add_argument("--null-option", action="append", default=[], metavar="FIELD=VALUE",
                   help="an option of --null-attack (repeatable)")
    s.set_defaults(fn=cmd_calibrate)

    s = sub.add_parser("verify", help="swap-and-detect a suspect checkpoint: CRASHED / UNWATERMARKED / COPY")
    add_run_args(s)
    add_data_args(s)
    s.add_argument("--suspect", default=None, help="checkpoint folder")
    s.add_argument("--remote", default=None, help="audit server URL (ws://HOST:PORT) instead of a checkpoint")
    s.add_argument("--token-file", default=None, help="bearer token for --remote (default: $GUARDVLA_AUDIT_TOKEN)")
    s.add_argument("--protocol", default="guardvla", choices=("guardvla", "openpi"),
                   help="the --remote server's wire format: ours, or openpi's (a server with infer only gets the "
                        "SR gate and an INCONCLUSIVE decision)")
    s.add_argument("--key", required=True, help="ownership key folder, or a model name in the registry")
    s.add_argument("--registry", default=None, help="registry file for the audit log (default: $GUARDVLA_REGISTRY "
                   "or <output_dir>/registry.db)")
    s.add_argument("--suspect-seen", default=None, metavar="DATE",
                   help="when the suspect first appeared (ISO-8601): the record says whether the key's commitment "
                        "predates it")
    s.add_argument("--tsa-cert", action="append", default=[], metavar="PEM",
                   help="a timestamp authority's certificate you trust (repeatable): a commitment stamped by it is "
                        "dated by its time, not the owner's clock")
    s.add_argument("--no-log", action="store_true", help="do not append this verification to the audit log")
    s.add_argument("--out", default=None, help="folder for result.json and the report")
    s.add_argument("--format", default="md", choices=("md", "html"))
    s.set_defaults(fn=cmd_verify)

    s = sub.add_parser("demo", help="the embedded default end to end: variants, negatives, key, verification")
    add_run_args(s)
    add_env_args(s)
    add_data_args(s)
    s.set_defaults(fn=cmd_demo)
