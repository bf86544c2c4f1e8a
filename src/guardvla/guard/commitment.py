"""Commitments: the owner's signed, dated statement of which imprint keys a release was trained with.

The exact p-value is a false-claim probability only when the imprint key was fixed before the suspect existed: a
claimant who draws keys after seeing a model can find one that calls any model a copy (issue 53's forgery). A
commitment fixes the keys at release: it holds the sha256 of every imprint key of the release (never the keys
themselves), the sha256 of the released weights, the time and the owner's Ed25519 signature over all of it. Its
one-line form (``Commitment.line``) is meant for the model card or the release notes: that published line, and
the public place it appears, is what dates it; the time inside is the owner's own clock. An RFC 3161 token
(``stamped``, guardvla/timestamp.py) dates it independently: a timestamp authority signs the commitment's digest
with its own time, and a verifier who trusts that authority's certificate uses that time instead.

``commit`` makes one, ``save`` / ``load`` keep it (atomically; one-line errors), ``problems`` lists why a
commitment does not support a claim with a given imprint key (empty: it does): a bad signature, a key it does
not name, a time after the suspect was first seen.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import datetime as dt
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from guardvla import timestamp as TS
from guardvla.errors import GuardVLAError
from guardvla.io import atomic_write_json, sha256_file
from guardvla.signing import ALGORITHM, Identity, verify

FORMAT = "guardvla-commitment/1"
FIELDS = ("format", "imprint_keys", "weights_sha256", "committed_at", "signer", "algorithm")
"""What the signature covers (canonical JSON of these fields, sorted keys, no spaces)."""


def key_hash(imprint_key: str) -> str:
    """What a commitment names an imprint key by: sha256 of its hex string (the key itself stays secret)."""
    return hashlib.sha256(imprint_key.encode()).hexdigest()


def parse_time(text: str, what: str = "time") -> dt.datetime:
    """An ISO-8601 date or time as an aware UTC datetime (a date alone: its start, UTC)."""
    try:
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except (TypeError, ValueError):
        raise GuardVLAError(f"{what} {text!r} is not an ISO-8601 date or time (2026-12-25 or "
                            "2026-12-25T10:00:00Z)") from None
    return t.replace(tzinfo=dt.timezone.utc) if t.tzinfo is None else t.astimezone(dt.timezone.utc)


@dataclass(frozen=True)
class Commitment:
    imprint_keys: tuple[str, ...]
    """sha256 (hex) of every imprint key of the release (key_hash)."""
    weights_sha256: str
    committed_at: str
    """ISO-8601 UTC, the owner's clock."""
    signer: str
    signature: str
    algorithm: str = ALGORITHM
    format: str = FORMAT
    tsa_url: str | None = None
    """The timestamp authority that stamped the digest (None: not stamped)."""
    tsa_token: str | None = None
    """Its RFC 3161 token, base64 DER (outside the signature: the authority's own signature covers the digest)."""

    def body(self) -> bytes:
        d = {f: getattr(self, f) for f in FIELDS}
        d["imprint_keys"] = list(d["imprint_keys"])
        return json.dumps(d, sort_keys=True, separators=(",", ":")).encode()

    @property
    def digest(self) -> str:
        """sha256 of the signed body and its signature: the commitment's name in the published line."""
        return hashlib.sha256(self.body() + self.signature.encode()).hexdigest()

    @property
    def time(self) -> dt.datetime:
        return parse_time(self.committed_at, "committed_at")

    def line(self) -> str:
        """The one line to publish with the release (model card, release notes)."""
        return (f"GuardVLA commitment sha256:{self.digest} ({len(self.imprint_keys)} imprint key(s), weights "
                f"sha256:{self.weights_sha256[:16]}, {self.committed_at}, signer {self.signer[:16]})")

    def stamped(self, url: str, timeout: float = 30.0) -> "Commitment":
        """This commitment with an RFC 3161 token from the authority at ``url`` over its digest."""
        token = TS.stamp(bytes.fromhex(self.digest), url, timeout)
        return dataclasses.replace(self, tsa_url=url, tsa_token=base64.b64encode(token).decode())

    def stamp(self, trusted: tuple[bytes, ...] = ()) -> TS.Stamp | None:
        """The checked timestamp (None: not stamped); raises a one-line GuardVLAError when it does not hold."""
        if self.tsa_token is None:
            return None
        try:
            token = base64.b64decode(self.tsa_token, validate=True)
        except (binascii.Error, ValueError):
            raise GuardVLAError("timestamp token is not base64") from None
        return TS.check(token, bytes.fromhex(self.digest), list(trusted))

    def dated(self, trusted: tuple[bytes, ...] = ()) -> tuple[dt.datetime, str]:
        """When the commitment existed at the latest, and on whose word: a trusted authority's timestamp, else the
        owner's clock (an untrusted or broken timestamp dates nothing)."""
        try:
            st = self.stamp(trusted)
        except GuardVLAError:
            st = None
        if st is not None and st.trusted:
            return st.time, f"RFC 3161 timestamp by {st.authority} (a trusted authority), {st.time.isoformat()}"
        if st is not None:
            return self.time, (f"{TIME_SOURCE} (its RFC 3161 timestamp by {st.authority} is not checked against a "
                               "trusted certificate: pass --tsa-cert)")
        return self.time, TIME_SOURCE

    def signed(self) -> bool:
        return self.algorithm == ALGORITHM and verify(self.signer, self.signature, self.body())

    def problems(self, imprint_key: str | None, suspect_seen: dt.datetime | None = None,
                 trusted: tuple[bytes, ...] = ()) -> list[str]:
        """Why this commitment does not support a claim made with ``imprint_key`` (empty: it does); with
        ``suspect_seen`` (when the suspect first appeared), also when it does not predate it (by a trusted
        timestamp when it has one, else by its own time); a timestamp that does not hold is a problem."""
        out = []
        if not self.signed():
            out.append("its signature does not hold (the commitment was changed after it was signed)")
        try:
            self.stamp(trusted)
        except GuardVLAError as e:
            out.append(f"its {e}")
        if imprint_key is None:
            out.append("the key has no imprint key to commit to (no exact test)")
        elif key_hash(imprint_key) not in self.imprint_keys:
            out.append("it does not name this key's imprint key (a commitment for another key)")
        at, _ = self.dated(trusted)
        if suspect_seen is not None and not at < suspect_seen:
            out.append(f"it was made at {at.isoformat()}, not before the suspect was first seen "
                       f"({suspect_seen.isoformat()})")
        return out

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not f.name.startswith("tsa_")}
        stamp = {"timestamp": {"authority_url": self.tsa_url, "token": self.tsa_token}} if self.tsa_token else {}
        return {**d, "imprint_keys": list(self.imprint_keys), "digest": self.digest, "line": self.line(), **stamp}

    @classmethod
    def from_dict(cls, d: Any, where: str = "commitment") -> "Commitment":
        if not isinstance(d, dict):
            raise GuardVLAError(f"{where} is a {type(d).__name__}, not an object")
        if d.get("format") != FORMAT:
            raise GuardVLAError(f"{where} has an unknown format {d.get('format')!r} (expected {FORMAT})")
        missing = [f for f in ("imprint_keys", "weights_sha256", "committed_at", "signer", "signature") if f not in d]
        if missing:
            raise GuardVLAError(f"{where} has no {', '.join(missing)}")
        keys = d["imprint_keys"]
        if not isinstance(keys, list) or not all(isinstance(k, str) and len(k) == 64 for k in keys):
            raise GuardVLAError(f"{where}.imprint_keys is not a list of sha256 hex digests")
        for f in ("weights_sha256", "committed_at", "signer", "signature"):
            if not isinstance(d[f], str):
                raise GuardVLAError(f"{where}.{f} is not a string")
        parse_time(d["committed_at"], f"{where}.committed_at")
        stamp = d.get("timestamp")
        if stamp is not None and not (isinstance(stamp, dict) and isinstance(stamp.get("token"), str)
                                      and isinstance(stamp.get("authority_url"), str)):
            raise GuardVLAError(f"{where}.timestamp is not an object with authority_url and token strings")
        return cls(tuple(keys), d["weights_sha256"], d["committed_at"], d["signer"], d["signature"],
                   d.get("algorithm", ALGORITHM), tsa_url=stamp["authority_url"] if stamp else None,
                   tsa_token=stamp["token"] if stamp else None)


def commit(imprint_keys: list[str], weights: Path, identity: Identity | None = None,
           now: dt.datetime | None = None) -> Commitment:
    """The owner's commitment to ``imprint_keys`` (their hex strings) for the release whose weights are the
    ``model.safetensors`` of checkpoint folder ``weights``, signed by ``identity`` (default: guardvla.signing's)."""
    if not imprint_keys:
        raise GuardVLAError("a commitment names at least one imprint key")
    w = Path(weights) / "model.safetensors"
    if not w.is_file():
        raise GuardVLAError(f"no released weights at {w}")
    ident = identity or Identity.load()
    at = (now or dt.datetime.now(dt.timezone.utc)).astimezone(dt.timezone.utc).isoformat(timespec="seconds")
    unsigned = Commitment(tuple(sorted({key_hash(k) for k in imprint_keys})), sha256_file(w), at, ident.public_hex, "")
    return dataclasses.replace(unsigned, signature=ident.sign(unsigned.body()))


FILE = "commitment.json"
"""Where a key folder (or a run folder, for the release) keeps its commitment."""
NO_COMMITMENT = ("no prior commitment: a key chosen after seeing the suspect can match any model (commit the "
                 "release's imprint keys before release: guardvla key commit, and publish its line)")
TIME_SOURCE = "the owner's clock, signed; the published line with its public place dates it"


def status(path: Path | None, imprint_key: str | None, suspect_seen: dt.datetime | None = None,
           trusted: tuple[bytes, ...] = ()) -> dict[str, Any]:
    """What verification reports of a key's commitment (``path``: its commitment.json; None: an unsaved key, which
    has none): whether there is one, its digest and time and where that time comes from (``trusted``: PEM
    certificates of the timestamp authorities the verifier trusts), whether it predates the suspect (None: not
    asked), and whether it supports a claim."""
    out: dict[str, Any] = {"present": False, "supports_claim": False, "digest": None, "committed_at": None,
                           "imprint_keys": 0,
                           "time_source": None, "predates_suspect": None,
                           "suspect_seen": suspect_seen.isoformat() if suspect_seen else None, "problems": []}
    if path is None or not Path(path).is_file():
        out["problems"] = [NO_COMMITMENT]
        return out
    try:
        c = load(path)
    except GuardVLAError as e:
        out["problems"] = [str(e)]
        return out
    problems = c.problems(imprint_key, suspect_seen, trusted)
    at, source = c.dated(trusted)
    out.update(present=True, digest=c.digest, committed_at=c.committed_at, dated_at=at.isoformat(),
               time_source=source, imprint_keys=len(c.imprint_keys), timestamp_authority=c.tsa_url,
               predates_suspect=None if suspect_seen is None else at < suspect_seen,
               supports_claim=not problems, problems=problems, line=c.line())
    return out


def save(c: Commitment, path: Path) -> Path:
    atomic_write_json(Path(path), c.to_dict())
    return Path(path)


def load(path: Path) -> Commitment:
    path = Path(path)
    if not path.is_file():
        raise GuardVLAError(f"no commitment at {path}")
    try:
        d = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise GuardVLAError(f"commitment {path} is not valid JSON ({str(e)[:80]})") from None
    return Commitment.from_dict(d, f"commitment {path}")


__all__ = ["Commitment", "FILE", "FORMAT", "NO_COMMITMENT", "commit", "key_hash", "load", "parse_time", "save", "status"]
