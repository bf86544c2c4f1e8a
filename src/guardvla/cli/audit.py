"""``guardvla serve`` (the suspect's provider), ``guardvla registry add|list|show``, ``guardvla audit
log|show|verify`` and ``guardvla key verify|sign|identity``."""

from __future__ import annotations

import argparse
import contextlib
import json
import sqlite3
import sys
from pathlib import Path

from guardvla.audit.server import ServerConfig, build_server, read_tokens
from guardvla.config import GuardVLAError, apply_overrides
from guardvla.guard.commitment import commit
from guardvla.guard.commitment import load as load_commitment
from guardvla.guard.commitment import save as save_commitment
from guardvla.guard.key import check_key, load_key, sign_key
from guardvla.io import readable
from guardvla.ledger import Registry, default_path
from guardvla.models.base import read_checkpoint_meta
from guardvla.schema import Receipt, read_json
from guardvla.runconfig import RunConfig
from guardvla.signing import Identity


def _print(obj) -> None:
    print(json.dumps(obj, indent=2, default=str))


def read_token_file(path: str) -> str:
    """The verifier's token: the last field of the first non-comment line (``token`` or ``name token``)."""

    p = Path(path)
    if not p.is_file():
        raise GuardVLAError(f"token file not found: {p}")

    with readable(f"token file {p}"):
        text = p.read_text(encoding="utf-8")
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            return line.split()[-1]
    raise GuardVLAError(f"token file {p} is empty")


def cmd_serve(args) -> None:
    import logging
    import secrets

    import torch

    read_checkpoint_meta(args.model)  # a clear error before anything loads
    cfg = apply_overrides(ServerConfig(), [f"host={args.host}", f"port={args.port}", f"protocol={args.protocol}",
                                           *args.options])
    torch.set_num_threads(cfg.threads)
    if args.token_file:
        tokens = read_tokens(args.token_file)
    else:
        token = secrets.token_urlsafe(24)
        tokens = {token: "default"}
        print(f"no --token-file: generated the token for this session: {token}", file=sys.stderr, flush=True)
    handler = logging.FileHandler(args.log) if args.log else logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    logger = logging.getLogger("guardvla.audit")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    server = build_server(args.model, tokens, cfg)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass


def registry_path(args) -> Path:
    if getattr(args, "registry", None):
        return Path(args.registry)
    return default_path(Path(args.output_dir) / "registry.db")  # where verify with that output_dir logs


@contextlib.contextmanager
def _undamaged(path):
    """A registry command's SQLite errors as one line: the file is damaged."""
    try:
        yield
    except (sqlite3.DatabaseError, UnicodeDecodeError) as e:
        raise GuardVLAError(f"registry {path} is damaged: {' '.join(str(e).split())[:100]}") from None


def cmd_registry(args) -> None:
    add = args.action == "add"
    with _undamaged(registry_path(args)), \
            Registry(registry_path(args) if add else existing_registry(args), readonly=not add) as reg:
        if args.action == "add":
            _print(reg.add(args.model_name, args.key, args.checkpoint, args.notes))
        elif args.action == "list":
            _print(reg.list())
        else:
            _print(reg.show(args.model_name))


def existing_registry(args) -> Path:
    """The registry file a read-only command means; refused when there is none (it is never created here)."""

    path = registry_path(args)
    if not path.is_file():
        raise GuardVLAError(f"no registry at {path} (give --registry FILE, or register a model first: "
                            f"guardvla registry add NAME --key KEY)")
    return path


def cmd_audit(args) -> int | None:
    if args.action == "hand-over":
        with _undamaged(registry_path(args)), Registry(existing_registry(args)) as reg:
            _print(reg.hand_over(args.to, Identity.load(args.identity)))
        return None
    with _undamaged(registry_path(args)), Registry(existing_registry(args), readonly=True) as reg:
        if args.action == "log":
            _print(reg.audits(args.model_name, args.limit))
        elif args.action == "show":
            _print(reg.audit_record(args.id))
        else:
            receipts = [_read_receipt(f) for f in args.receipt]
            rep = reg.verify_log(receipts, signer=args.signer)
            _print(rep)
            return 0 if rep["ok"] else 1
    return None


def _read_receipt(path: str) -> dict:
    return read_json(Path(path), Receipt, f"receipt {path}").model_dump()


def _same_commitment(path: Path, made):
    """The commitment already at ``path`` when it names the same keys and weights, signed by the same owner."""
    if not path.is_file():
        return None
    old = load_commitment(path)
    same = (old.imprint_keys, old.weights_sha256, old.signer) == (made.imprint_keys, made.weights_sha256, made.signer)
    return old if same and old.signed() else None


def cmd_key(args) -> int | None:
    if args.action == "identity":
        ident = Identity.load(args.identity)
        _print({"identity": str(ident.path), "public_key": ident.public_hex, "fingerprint": ident.fingerprint})
        return None
    if args.action == "commit":
        key = load_key(args.key)
        keys = [key.imprint_key] if key.imprint_key else []
        for f in args.imprint_keys:  # the release's other imprint keys (a K-key release commits all K)
            keys += [k.strip() for k in Path(f).read_text().split() if k.strip()]
        if not keys:
            raise GuardVLAError(f"ownership key {args.key} has no imprint key (no exact test) and no "
                                "--imprint-keys were given: nothing to commit to")
        made = commit(keys, Path(args.model), Identity.load(args.identity))
        old = _same_commitment(key.commitment_path, made)
        if old is not None:  # the release is committed already: keep its date (a stamp is added, never re-dated)
            made = old
        if args.tsa:
            made = made.stamped(args.tsa, args.tsa_timeout)
        if old is None or args.tsa:
            save_commitment(made, key.commitment_path)
        stamp = made.stamp()
        _print({"commitment": str(key.commitment_path), "imprint_keys": len(made.imprint_keys),
                "committed_at": made.committed_at, "made_now": old is None,
                "timestamp": None if stamp is None else {"authority": stamp.authority, "url": made.tsa_url,
                                                         "time": stamp.time.isoformat()},
                "publish": made.line()})
        return None
    if args.action == "sign":
        load_key(args.key)  # intact files and sane thresholds before the owner's name goes on it
        rec = sign_key(args.key, Identity.load(args.identity))
        _print({"key": args.key, "signed_by": rec["public_key"]})
        return None
    rep = check_key(args.key, require_signed=not args.allow_unsigned)
    if args.signer and rep["signer"] and rep["signer"] != args.signer:
        rep["problems"].append(f"signed by {rep['signer'][:16]}, not by the expected {args.signer[:16]}")
        rep["ok"] = False
    _print(rep)
    return 0 if rep["ok"] else 1


def add_registry_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--registry", default=None,
                   help="registry file (default: $GUARDVLA_REGISTRY, else <output-dir>/registry.db)")
    p.add_argument("--output-dir", default=RunConfig.output_dir,
                   help="the runs folder whose registry.db is meant, as verify's --set output_dir=DIR (default: "
                        "%(default)s)")


def add_parsers(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("serve", help="serve a model for remote audits (act, vision features, LLM hidden states)")
    s.add_argument("--model", required=True, help="checkpoint folder")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", default=8765, type=int)
    s.add_argument("--token-file", default=None, help="'client-name token' per line (default: one generated token)")
    s.add_argument("--log", default=None, help="JSON-lines request log file (default: stderr)")
    s.add_argument("--protocol", default="guardvla", choices=("guardvla", "openpi"),
                   help="openpi: openpi's policy-server framing (an openpi-client WebsocketClientPolicy gets "
                        "actions; verify --remote --protocol openpi audits it)")
    s.add_argument("--option", dest="options", action="append", default=[], metavar="FIELD=VALUE",
                   help="a ServerConfig field, e.g. --option rate=50 --option max_batch=64")
    s.set_defaults(fn=cmd_serve)

    s = sub.add_parser("registry", help="the ownership-key registry: add | list | show")
    rsub = s.add_subparsers(dest="action", required=True)
    a = rsub.add_parser("add", help="register a protected model and a calibrated key")
    a.add_argument("model_name")
    a.add_argument("--key", required=True, help="ownership key folder")
    a.add_argument("--checkpoint", default=None, help="the protected checkpoint (its weights' sha256 is stored)")
    a.add_argument("--notes", default="")
    a = rsub.add_parser("list", help="registered models")
    a2 = rsub.add_parser("show", help="one model: keys, thresholds, recent audits")
    a2.add_argument("model_name")
    for p in (a, a2, rsub.choices["add"]):
        add_registry_arg(p)
    s.set_defaults(fn=cmd_registry)

    s = sub.add_parser("audit", help="the tamper-evident verification log: log | show ID | verify | hand-over")
    asub = s.add_subparsers(dest="action", required=True)
    a = asub.add_parser("log", help="recent verifications, newest first")
    a.add_argument("--model", dest="model_name", default=None, help="only this registered model")
    a.add_argument("--limit", type=int, default=50)
    a2 = asub.add_parser("show", help="the full result record of one verification")
    a2.add_argument("id", type=int)
    a3 = asub.add_parser("verify", help="check the hash chain, the signed heads and the triggers (exit 1: tampered)")
    a3.add_argument("--receipt", action="append", default=[], metavar="FILE",
                    help="a verification's receipt.json: its row must still be in the log, unchanged")
    a3.add_argument("--signer", default=None, help="the public key (hex) the log's first head must be signed by "
                    "(default: whoever signed it; later heads must be its signer's, moved on only by hand-overs)")
    a4 = asub.add_parser("hand-over", help="hand the log to another identity (a chained row you sign): after it, "
                         "only its heads are valid")
    a4.add_argument("--to", required=True, metavar="PUBLIC_KEY", help="the new signer's public key (64 hex digits)")
    a4.add_argument("--identity", default=None, help="your signing key file (the log's current signer)")
    for p in (a, a2, a3, a4):
        add_registry_arg(p)
    s.set_defaults(fn=cmd_audit)

    s = sub.add_parser("key", help="ownership keys: verify KEY | sign KEY | commit KEY | identity")
    ksub = s.add_subparsers(dest="action", required=True)
    a = ksub.add_parser("verify", help="check a key folder: files, checksums, signature, thresholds (exit 1: bad)")
    a.add_argument("key")
    a.add_argument("--signer", default=None, help="the owner's public key (hex) the signature must be of")
    a.add_argument("--allow-unsigned", action="store_true", help="an unsigned key is not a problem")
    a2 = ksub.add_parser("sign", help="sign a key folder with your identity (its owner's act)")
    a2.add_argument("key")
    a3 = ksub.add_parser("identity", help="your signing identity (made on first use): path and public key")
    a4 = ksub.add_parser("commit", help="commit to the key's imprint key for a release (signed, dated; publish the "
                         "printed line with the release): verify makes no claim without it")
    a4.add_argument("key")
    a4.add_argument("--model", required=True, help="the released checkpoint folder (its weights are named)")
    a4.add_argument("--imprint-keys", action="append", default=[], metavar="FILE",
                    help="a file of the release's other imprint keys (hex, whitespace-separated; repeatable)")
    a4.add_argument("--tsa", default=None, metavar="URL",
                    help="an RFC 3161 timestamp authority: its signed time over the commitment's digest dates it "
                         "(an existing commitment for the same keys and weights is stamped, not re-dated)")
    a4.add_argument("--tsa-timeout", type=float, default=30.0, help="seconds to wait for the authority")
    for p in (a2, a3, a4):
        p.add_argument("--identity", default=None, help="signing key file (default: $GUARDVLA_SIGNING_KEY, else "
                       "~/.config/guardvla/signing-key.pem)")
    s.set_defaults(fn=cmd_key)
