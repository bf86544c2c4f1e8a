"""The owner's secrets of a run, drawn at random: the secret message and the carrier key.

An adversary who knows the paper, this code and every default can embed a public secret themselves: with the
paper's printed message (``PAPER_SECRET``) and the carrier's key 0, the invariance attack needs nothing leaked. So every preset but
``paper`` has ``guard.owner_secret = 'draw'`` and ``guard.carrier_key = 'draw'``: the first stage of a run that
needs them draws a message of the carrier's size and 128 bits of carrier key with ``secrets`` (the OS's CSPRNG)
and keeps them in ``<run>/owner-secrets.json``; every later stage of the run reads them back. The ownership key
holds both (signed); reports never print them.

``resolve_secrets(cfg)`` returns the run config with the drawn values in place of 'draw' (a config with nothing
to draw comes back as it is): every stage calls it first, so one run folder has one secret.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import secrets
from pathlib import Path

from guardvla.runconfig import RunConfig
from guardvla.runconfig.guard import SECRET_DRAW
from guardvla.errors import GuardVLAError
from guardvla.io import atomic_write_json, readable
from guardvla.run.layout import RunLayout
from guardvla.run.presets import PAPER_SECRET

SECRETS_FILE = "owner-secrets.json"
CARRIER_KEY_BITS = 128
PUBLIC_SECRETS = (PAPER_SECRET,)
"""Secrets printed in the paper or in this package's docs: a key made with one is flagged (``low_entropy``)."""


def secrets_path(cfg: RunConfig) -> Path:
    return RunLayout.of(cfg).root / SECRETS_FILE


def draw_message(bits: int, avoid: set[str]) -> str:
    """A uniformly random message of ``bits`` bits, none of ``avoid`` (the plan's other owner and extra secrets)."""
    if len(avoid) >= 2 ** bits:
        raise GuardVLAError(f"no {bits}-bit secret is left to draw besides {sorted(avoid)}")
    while True:
        m = format(secrets.randbits(bits), f"0{bits}b")
        if m not in avoid:
            return m


def _check(record: object, path: Path, bits: int) -> dict[str, str]:
    ok = (isinstance(record, dict) and isinstance(record.get("owner_secret"), str)
          and isinstance(record.get("carrier_key"), str) and set(record["owner_secret"]) <= {"0", "1"}
          and len(record["owner_secret"]) == bits and all(c in "0123456789abcdef" for c in record["carrier_key"])
          and len(record["carrier_key"]) * 4 >= CARRIER_KEY_BITS)
    if not ok:
        raise GuardVLAError(f"{path} is not a run's drawn secrets (expected owner_secret of {bits} bits and a "
                            f"carrier_key of {CARRIER_KEY_BITS // 4} hex digits)")
    return record  # type: ignore[return-value]


def resolve_secrets(cfg: RunConfig, draw: bool = True) -> RunConfig:
    """``cfg`` with the run's drawn secret and carrier key in place of 'draw' (drawn now, under a lock, when the
    run has none yet and ``draw``; otherwise a one-line error)."""
    g = cfg.guard
    if g.drawn:
        return cfg
    path = secrets_path(cfg)
    bits = g.message_bits
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.is_file():
            with readable(f"the run's secrets {path}"):
                record = _check(json.loads(path.read_text()), path, bits)
        elif draw:
            avoid = {s for s in (g.plan.other_owner, *g.imprint.extra_secrets) if s}
            record = {"owner_secret": draw_message(bits, avoid),
                      "carrier_key": secrets.token_hex(CARRIER_KEY_BITS // 8)}
            atomic_write_json(path, record)
        else:
            raise GuardVLAError(f"run {cfg.name!r} has no drawn secrets ({path} is missing): protect its models first")
    changes = {}
    if g.owner_secret == SECRET_DRAW:
        changes["owner_secret"] = record["owner_secret"]
    if g.carrier_key == SECRET_DRAW:
        changes["carrier_key"] = record["carrier_key"]
    return dataclasses.replace(cfg, guard=dataclasses.replace(g, **changes))


def secret_strength(secret: str, carrier_key_value: int, keyed: bool, drawn_hex: str = "") -> dict[str, object]:
    """How guessable a key's secret is: the carrier key's bits (``drawn_hex``: the bits it was drawn with, 4 per
    hex digit; else the value's bit length, 0 for key 0), the message's bits, and ``low_entropy`` when the message is
    a public one or a keyed carrier's key has under 64 bits."""
    key_bits = 4 * len(drawn_hex) if drawn_hex else int(carrier_key_value).bit_length()
    low = secret in PUBLIC_SECRETS or (keyed and key_bits < 64)
    return {"carrier_key_bits": key_bits, "message_bits": len(secret), "low_entropy": bool(low)}
