"""The ownership ledger (``guardvla registry``, ``guardvla audit``): protected models, their signed keys and a
hash-chained, signed log of every verification.

An embedded SQLite file (``--registry``, else ``$GUARDVLA_REGISTRY``, else ``<output_dir>/registry.db``, i.e.
``runs/registry.db``). The schema is versioned with ``PRAGMA user_version`` and migrated forward on open, inside
one write transaction, so two processes opening an old file migrate it once. Writers take the write lock up front (``BEGIN IMMEDIATE``) and wait
for it (busy timeout), and the file runs in WAL mode, so concurrent verifiers and readers are safe.

A key is identified by the sha256 of its ``checksums.json`` (which covers key.json, thresholds included, and both
trigger modules): a recalibrated key is a new key version of the same model. A key must carry its owner's
signature (guard/key.py), and every later version of a model's key must be signed by the same owner.

The audit log is tamper-evident, not only append-only:
- triggers refuse UPDATE, DELETE and an INSERT at or below the last id (so REPLACE cannot rewrite a row);
- each row commits to the previous row's hash (``row_hash = sha256(prev_hash, the row's fields)``), and each
  append signs the new head (registry id, row id, row hash) with the verifier's identity (guardvla.signing) into
  ``heads``; the signed head is also handed out as the verification's receipt (the report folder's receipt.json);
- ``verify_log`` (``guardvla audit verify``) recomputes the chain and the signatures and checks the triggers: any
  edit, insertion, reordering or deletion inside the log, or a dropped or altered trigger, is reported. Cutting
  rows off the end together with their heads leaves a shorter valid log: a receipt of a later row shows it.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import getpass
import hashlib
import json
import math
import os
import re
import socket
import sqlite3
import time
from pathlib import Path
from typing import Any

from guardvla.config import GuardVLAError
from guardvla.guard.key import key_signer, load_key
from guardvla.guard.verdict import Verdict
from guardvla.io import sha256_file
from guardvla.schema import model_name
from guardvla.signing import Identity, verify

REGISTRY_ENV = "GUARDVLA_REGISTRY"
DEFAULT_PATH = Path("runs") / "registry.db"

MIGRATIONS: tuple[str, ...] = (
    # 1: models, keys, the audit log and its append-only triggers
    """
    CREATE TABLE models (id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, checkpoint TEXT,
                         checkpoint_sha256 TEXT, notes TEXT NOT NULL DEFAULT '', created_at TEXT NOT NULL);
    CREATE TABLE keys (id INTEGER PRIMARY KEY, model_id INTEGER NOT NULL REFERENCES models(id), path TEXT NOT NULL,
                       digest TEXT NOT NULL UNIQUE, checksums TEXT NOT NULL, thresholds TEXT NOT NULL,
                       created_at TEXT NOT NULL);
    CREATE TABLE audits (id INTEGER PRIMARY KEY, at TEXT NOT NULL, key_digest TEXT NOT NULL, key_path TEXT NOT NULL,
                         suspect TEXT NOT NULL, decision TEXT NOT NULL, sr REAL, wic REAL, record TEXT NOT NULL,
                         report_path TEXT);
    CREATE TRIGGER audits_no_update BEFORE UPDATE ON audits BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
    CREATE TRIGGER audits_no_delete BEFORE DELETE ON audits BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
    """,
    # 2: where a verification ran (local / remote) and who ran it; an index for per-key history
    """
    ALTER TABLE audits ADD COLUMN mode TEXT NOT NULL DEFAULT 'local';
    ALTER TABLE audits ADD COLUMN verifier TEXT NOT NULL DEFAULT '';
    CREATE INDEX audits_by_key ON audits(key_digest, at);
    """,
)
GENESIS = "0" * 64
HEAD_FORMAT = "guardvla-audit-head/1"
CHAIN_FIELDS = ("id", "at", "key_digest", "key_path", "suspect", "decision", "sr", "wic", "record", "report_path",
                "mode", "verifier")
"""The fields of an audit row its hash covers (with the previous row's hash)."""
TRIGGERS = {
    "audits_no_update": "CREATE TRIGGER audits_no_update BEFORE UPDATE ON audits BEGIN SELECT RAISE(ABORT, "
                        "'the audit log is append-only'); END",
    "audits_no_delete": "CREATE TRIGGER audits_no_delete BEFORE DELETE ON audits BEGIN SELECT RAISE(ABORT, "
                        "'the audit log is append-only'); END",
    "audits_append_only": "CREATE TRIGGER audits_append_only BEFORE INSERT ON audits WHEN NEW.id IS NULL OR "
                          "NEW.id <= (SELECT IFNULL(MAX(id), 0) FROM audits) BEGIN SELECT RAISE(ABORT, "
                          "'the audit log is append-only'); END",
    "heads_no_update": "CREATE TRIGGER heads_no_update BEFORE UPDATE ON heads BEGIN SELECT RAISE(ABORT, "
                       "'the audit log is append-only'); END",
    "heads_no_delete": "CREATE TRIGGER heads_no_delete BEFORE DELETE ON heads BEGIN SELECT RAISE(ABORT, "
                       "'the audit log is append-only'); END",
    "heads_append_only": "CREATE TRIGGER heads_append_only BEFORE INSERT ON heads WHEN NEW.audit_id IN "
                         "(SELECT audit_id FROM heads) BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END",
}
"""Every trigger of the log, as created; verify_log compares sqlite_master's text with these."""


def row_hash(prev: str, row: dict[str, Any]) -> str:
    """The chained hash of one audit row: sha256 of the previous row's hash and the row's CHAIN_FIELDS."""
    body = json.dumps([prev, *[row[f] for f in CHAIN_FIELDS]], separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(body.encode()).hexdigest()


def head_message(registry_id: str, audit_id: int, digest: str) -> bytes:
    """What a signed head (and a receipt) signs."""
    return f"{HEAD_FORMAT}|{registry_id}|{audit_id}|{digest}".encode()


def _chain(db: sqlite3.Connection) -> None:
    """Migration 3: signers of keys, the hash chain over the rows already logged, the signed heads."""
    import secrets

    for stmt in ("ALTER TABLE keys ADD COLUMN signer TEXT", "ALTER TABLE audits ADD COLUMN prev_hash TEXT",
                 "ALTER TABLE audits ADD COLUMN row_hash TEXT",
                 "CREATE TABLE registry_meta (name TEXT PRIMARY KEY, value TEXT NOT NULL)",
                 "CREATE TABLE heads (audit_id INTEGER PRIMARY KEY, row_hash TEXT NOT NULL, public_key TEXT NOT NULL,"
                 " signature TEXT NOT NULL, at TEXT NOT NULL)", "DROP TRIGGER IF EXISTS audits_no_update"):
        db.execute(stmt)
    rid = secrets.token_hex(16)
    db.execute("INSERT INTO registry_meta VALUES ('id', ?)", (rid,))
    rows = db.execute(f"SELECT {', '.join(CHAIN_FIELDS)} FROM audits ORDER BY id").fetchall()
    prev, ident = GENESIS, (Identity.load() if rows else None)
    for r in rows:
        h = row_hash(prev, dict(r))
        db.execute("UPDATE audits SET prev_hash = ?, row_hash = ? WHERE id = ?", (prev, h, r["id"]))
        db.execute("INSERT INTO heads VALUES (?,?,?,?,?)",
                   (r["id"], h, ident.public_hex, ident.sign(head_message(rid, r["id"], h)), _now()))
        prev = h
    db.execute("INSERT INTO registry_meta VALUES ('chained_at_migration', ?)", (str(len(rows)),))
    for name, sql in TRIGGERS.items():
        if name != "audits_no_delete":
            db.execute(sql)


MIGRATIONS = (*MIGRATIONS, _chain)
SCHEMA_VERSION = len(MIGRATIONS)


BUSY_TIMEOUT_S = 60.0


def _retry_locked(fn, timeout_s: float = BUSY_TIMEOUT_S):
    """Call ``fn`` again (with a short growing sleep) while SQLite says the file is locked or busy."""
    deadline, pause = time.monotonic() + timeout_s, 0.005
    while True:
        try:
            return fn()
        except sqlite3.OperationalError as e:
            if not any(w in str(e) for w in ("locked", "busy")) or time.monotonic() > deadline:
                raise
            time.sleep(pause)
            pause = min(pause * 2, 0.2)


def default_path(fallback: Path = DEFAULT_PATH) -> Path:
    """$GUARDVLA_REGISTRY, else ``fallback`` (``guardvla verify`` passes <output_dir>/registry.db)."""
    return Path(os.environ.get(REGISTRY_ENV) or fallback)


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds")


def key_digest(key_path: str | Path) -> str:
    p = Path(key_path) / "checksums.json"
    if not p.is_file():
        raise GuardVLAError(f"no ownership key at {key_path} (checksums.json missing)")
    return sha256_file(p)


HANDOVER = "HANDOVER"
"""The decision column of a hand-over row: the log's signer hands the log to another identity."""
HANDOVER_FORMAT = "guardvla-audit-handover/1"


def handover_message(registry_id: str, audit_id: int, old: str, new: str) -> bytes:
    """What the old identity signs to hand the log over to ``new``."""
    return f"{HANDOVER_FORMAT}|{registry_id}|{audit_id}|{old}|{new}".encode()


class Registry:
    def __init__(self, path: str | Path | None = None, upto: int = SCHEMA_VERSION, readonly: bool = False):
        """Open (and create or migrate) the registry; ``upto`` stops migrating at that version (tests).
        ``readonly``: open an existing registry for reading only (nothing is created, migrated or written; a
        missing, empty or older file is refused)."""
        self.path = Path(path) if path is not None else default_path()
        self.readonly = readonly
        if readonly:
            self._open_readonly()
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.db = sqlite3.connect(str(self.path), timeout=BUSY_TIMEOUT_S, isolation_level=None)
            self.db.row_factory = sqlite3.Row
            self.db.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
            self.db.execute("PRAGMA foreign_keys = ON")
            # Switching a new file to WAL needs an exclusive lock, and SQLite answers "database is locked" there
            # at once, without its busy handler, when another process is opening the same new file: retry.
            _retry_locked(lambda: self.db.execute("PRAGMA journal_mode = WAL").fetchone())
            _retry_locked(lambda: self._migrate(upto))
        except sqlite3.DatabaseError as e:
            raise GuardVLAError(f"registry {self.path} cannot be opened: {e}") from None

    def _open_readonly(self) -> None:
        if not self.path.is_file() or self.path.stat().st_size == 0:
            raise GuardVLAError(f"no registry at {self.path} ({'an empty file' if self.path.is_file() else 'none'};"
                                " a read command never creates one)")
        try:
            self.db = sqlite3.connect(f"file:{self.path.resolve()}?mode=ro", uri=True, timeout=BUSY_TIMEOUT_S,
                                      isolation_level=None)
            self.db.row_factory = sqlite3.Row
            v = self.version
        except sqlite3.DatabaseError as e:
            raise GuardVLAError(f"registry {self.path} is damaged: {e}") from None
        if v != SCHEMA_VERSION:
            self.db.close()
            raise GuardVLAError(f"registry {self.path} has schema version {v}, this GuardVLA reads "
                                f"{SCHEMA_VERSION}" + (": a writing command (registry add) migrates it"
                                                       if v < SCHEMA_VERSION else ": upgrade guardvla"))

    # --- schema ---------------------------------------------------------------------------------------------
    @property
    def version(self) -> int:
        return int(self.db.execute("PRAGMA user_version").fetchone()[0])

    def _migrate(self, upto: int) -> None:
        v = self.version
        if v > SCHEMA_VERSION:
            raise GuardVLAError(f"registry {self.path} has schema version {v}, newer than this GuardVLA "
                                f"({SCHEMA_VERSION}): upgrade guardvla")
        if v >= upto:
            return
        with self._write():
            v = self.version  # re-read under the write lock: another process may have migrated meanwhile
            for n in range(v, upto):
                if callable(MIGRATIONS[n]):
                    MIGRATIONS[n](self.db)
                else:
                    for stmt in _statements(MIGRATIONS[n]):
                        self.db.execute(stmt)
                self.db.execute(f"PRAGMA user_version = {n + 1}")

    @contextlib.contextmanager
    def _write(self):
        """One write transaction, holding the write lock from its start."""
        self.db.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        self.db.execute("COMMIT")

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "Registry":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- models and keys --------------------------------------------------------------------------------------
    def add(self, name: str, key_path: str | Path, checkpoint: str | Path | None = None, notes: str = "") -> dict:
        """Register a protected model (once) and a key version for it; an already registered key, an unsigned
        one, or one signed by another owner than the model's first key is an error."""

        model_name(name)
        key = load_key(key_path, require_signed=True)  # refuses a tampered, unsigned or out-of-range key
        if not key.calibrated:
            raise GuardVLAError(f"ownership key {key_path} is not calibrated: run `guardvla calibrate` first")
        digest = key_digest(key_path)
        ck_sha = None
        if checkpoint is not None:
            w = Path(checkpoint) / "model.safetensors"
            if not w.is_file():
                raise GuardVLAError(f"no checkpoint weights at {w}")
            ck_sha = sha256_file(w)
        checksums = (Path(key_path) / "checksums.json").read_text()
        th = {k: v for k, v in key.thresholds.to_dict().items() if k != "reference_histogram"}
        with self._write():
            if self.db.execute("SELECT 1 FROM keys WHERE digest = ?", (digest,)).fetchone():
                raise GuardVLAError(f"key {key_path} (digest {digest[:12]}) is already registered")
            row = self.db.execute("SELECT id, checkpoint_sha256 FROM models WHERE name = ?", (name,)).fetchone()
            if row is None:
                mid = self.db.execute(
                    "INSERT INTO models (name, checkpoint, checkpoint_sha256, notes, created_at) VALUES (?,?,?,?,?)",
                    (name, str(checkpoint) if checkpoint else None, ck_sha, notes, _now())).lastrowid
            else:
                mid = row["id"]
                if ck_sha and row["checkpoint_sha256"] and ck_sha != row["checkpoint_sha256"]:
                    raise GuardVLAError(f"model {name!r} is registered with other weights (sha256 "
                                        f"{row['checkpoint_sha256'][:12]}, given {ck_sha[:12]})")
                pinned = self._signer(mid)
                if pinned and pinned != key.signer:
                    raise GuardVLAError(f"key {key_path} is signed by {key.signer[:16]}, but model {name!r} is "
                                        f"registered by {pinned[:16]}: only its owner adds key versions")
            self.db.execute("INSERT INTO keys (model_id, path, digest, checksums, thresholds, created_at, signer) "
                            "VALUES (?,?,?,?,?,?,?)", (mid, str(Path(key_path).resolve()), digest, checksums,
                                                       json.dumps(th), _now(), key.signer))
        return self.show(name)

    def _signer(self, model_id: int) -> str | None:
        """The signer of a model's first signed key (every later version must have it)."""
        r = self.db.execute("SELECT signer FROM keys WHERE model_id = ? AND signer IS NOT NULL ORDER BY id LIMIT 1",
                            (model_id,)).fetchone()
        return r["signer"] if r else None

    def has_model(self, name: str) -> bool:
        return self.db.execute("SELECT 1 FROM models WHERE name = ?", (name,)).fetchone() is not None

    def list(self) -> list[dict[str, Any]]:
        rows = self.db.execute(
            "SELECT m.name, m.checkpoint, m.created_at, COUNT(DISTINCT k.id) AS keys, "
            "(SELECT COUNT(*) FROM audits a JOIN keys k2 ON a.key_digest = k2.digest WHERE k2.model_id = m.id) "
            "AS audits FROM models m LEFT JOIN keys k ON k.model_id = m.id GROUP BY m.id ORDER BY m.id").fetchall()
        return [dict(r) for r in rows]

    def show(self, name: str, audits: int = 10) -> dict[str, Any]:
        m = self.db.execute("SELECT * FROM models WHERE name = ?", (name,)).fetchone()
        if m is None:
            known = [r[0] for r in self.db.execute("SELECT name FROM models ORDER BY id")]
            raise GuardVLAError(f"no protected model {name!r} in {self.path} (registered: {', '.join(known) or 'none'})")
        keys = [dict(r) | {"thresholds": json.loads(r["thresholds"])} for r in self.db.execute(
            "SELECT id, path, digest, signer, thresholds, created_at FROM keys WHERE model_id = ? ORDER BY id", (m["id"],))]
        return {"model": dict(m), "keys": keys, "audits": self.audits(name, audits)}

    def key_path(self, name: str) -> Path:
        """The newest key of a registered model; refused when its files no longer match the registered digest."""
        keys = self.show(name, 0)["keys"]
        if not keys:
            raise GuardVLAError(f"model {name!r} has no key in {self.path}")
        k = keys[-1]
        if not (Path(k["path"]) / "checksums.json").is_file() or key_digest(k["path"]) != k["digest"]:
            raise GuardVLAError(f"the key registered for {name!r} at {k['path']} is missing or was changed (a "
                                f"recalibrated key is a new version: guardvla registry add {name} --key {k['path']})")

        if k.get("signer") and key_signer(k["path"]) != k["signer"]:
            raise GuardVLAError(f"the key registered for {name!r} at {k['path']} is no longer signed by its owner "
                                f"{k['signer'][:16]}")
        return Path(k["path"])

    # --- the audit log ----------------------------------------------------------------------------------------
    @property
    def registry_id(self) -> str:
        return self.db.execute("SELECT value FROM registry_meta WHERE name = 'id'").fetchone()[0]

    def log_audit(self, verdict: Verdict, key_path: str | Path, report_path: str | Path | None = None,
                  identity=None) -> dict[str, Any]:
        """Append one verification (its verdict, as its full record) to the chained log and sign the new head with
        ``identity`` (default: guardvla.signing's); returns the receipt: registry id, audit id, row hash, signer
        and signature (``verify_log`` checks receipts)."""

        if not isinstance(verdict, Verdict):
            raise GuardVLAError(f"the audit log records a Verdict (guard/verdict.py), not a {type(verdict).__name__}")
        record = verdict.to_dict()
        ident = identity or Identity.load()
        row = {"key_digest": key_digest(key_path), "key_path": str(Path(key_path).resolve()),
               "suspect": str(verdict.suspect), "decision": verdict.decision, "sr": _num(verdict.sr),
               "wic": _num(verdict.wic), "record": json.dumps(record), "mode": verdict.mode or "local",
               "report_path": str(report_path) if report_path else None}
        return self._append(row, ident)

    def _append(self, row: dict[str, Any], ident, expect_id: int | None = None) -> dict[str, Any]:
        """Chain ``row`` onto the log and sign its head with ``ident``, which must be the log's signer."""
        if self.readonly:
            raise GuardVLAError(f"registry {self.path} is open for reading only")
        try:
            verifier = f"{getpass.getuser()}@{socket.gethostname()}"
        except Exception:
            verifier = socket.gethostname()
        row = {**row, "at": _now(), "verifier": verifier}
        with self._write():
            signer = self.log_signer()
            if signer is not None and signer != ident.public_hex:
                raise GuardVLAError(f"the audit log of {self.path} is signed by {signer[:16]}, not by this identity "
                                    f"({ident.fingerprint}): its signer hands it over first (guardvla audit "
                                    "hand-over --to PUBLIC_KEY)")
            last = self.db.execute("SELECT id, row_hash FROM audits ORDER BY id DESC LIMIT 1").fetchone()
            row["id"] = (last["id"] if last else 0) + 1
            if expect_id is not None and row["id"] != expect_id:
                raise GuardVLAError("the audit log grew while the hand-over was signed: run it again")
            prev = last["row_hash"] if last else GENESIS
            h = row_hash(prev, row)
            cols = [*CHAIN_FIELDS, "prev_hash", "row_hash"]
            self.db.execute(f"INSERT INTO audits ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                            (*[row[f] for f in CHAIN_FIELDS], prev, h))
            rid = self.registry_id
            sig = ident.sign(head_message(rid, row["id"], h))
            self.db.execute("INSERT INTO heads VALUES (?,?,?,?,?)", (row["id"], h, ident.public_hex, sig, row["at"]))
        return {"format": HEAD_FORMAT, "registry_id": rid, "audit_id": row["id"], "row_hash": h,
                "public_key": ident.public_hex, "signature": sig}

    def log_signer(self) -> str | None:
        """Who signs the log's next head: the first head's signer, moved on by each valid hand-over."""
        current = None
        for r in self.db.execute("SELECT a.id, a.decision, a.record, h.public_key FROM audits a JOIN heads h ON "
                                 "h.audit_id = a.id ORDER BY a.id"):
            current = current or r["public_key"]
            if r["decision"] == HANDOVER:
                rec = json.loads(r["record"])
                if r["public_key"] == current and verify(current, rec.get("signature", ""), handover_message(
                        self.registry_id, r["id"], current, str(rec.get("new_key")))):
                    current = rec["new_key"]
        return current

    def hand_over(self, new_public_key: str, identity=None) -> dict[str, Any]:
        """Hand the log to ``new_public_key`` (64 hex digits): a chained row, signed by the current signer
        (``identity``, default guardvla.signing's), after which only the new identity's heads are valid."""
        if not re.fullmatch(r"[0-9a-f]{64}", str(new_public_key)):
            raise GuardVLAError(f"hand-over: {str(new_public_key)[:20]!r} is not a public key (64 hex digits)")
        ident = identity or Identity.load()
        current = self.log_signer()
        if current is not None and current != ident.public_hex:
            raise GuardVLAError(f"hand-over: the log is signed by {current[:16]}, not by you ({ident.fingerprint}):"
                                " only its signer hands it over")
        nxt = (self.db.execute("SELECT IFNULL(MAX(id), 0) FROM audits").fetchone()[0]) + 1
        sig = ident.sign(handover_message(self.registry_id, nxt, ident.public_hex, new_public_key))
        record = {"format": HANDOVER_FORMAT, "old_key": ident.public_hex, "new_key": new_public_key,
                  "signature": sig}
        return self._append({"key_digest": "", "key_path": "", "suspect": "", "decision": HANDOVER, "sr": None,
                             "wic": None, "record": json.dumps(record), "mode": "handover", "report_path": None},
                            ident, expect_id=nxt)

    def verify_log(self, receipts: list[dict[str, Any]] = (), signer: str | None = None) -> dict[str, Any]:
        """Check the whole log: triggers as created, ids 1..n, every row's hash chained and recomputed, every
        row's head present and signed by the log's signer (``signer`` when given, else the first head's; it
        changes only through a hand-over row signed by the signer before), and each receipt (log_audit's) still
        matching its row. Returns ``{ok, rows, signer, signers, handovers, problems}``; a damaged database is a
        verdict ("damaged: ..."), never an exception."""
        try:
            return self._verify_log(receipts, signer)
        except (sqlite3.DatabaseError, ValueError, TypeError, KeyError) as e:
            return {"registry": str(self.path), "ok": False, "rows": None, "signer": None, "signers": [],
                    "handovers": 0, "problems": [f"damaged: {' '.join(str(e).split())[:120]}"]}

    def _verify_log(self, receipts, signer: str | None) -> dict[str, Any]:
        problems: list[str] = []
        health = [r[0] for r in self.db.execute("PRAGMA quick_check(5)")]
        if health != ["ok"]:  # the file itself is damaged (a zeroed or torn page), whatever the log's rows say
            problems.append(f"damaged: {'; '.join(' '.join(str(h).split())[:80] for h in health)}")
        have = {r["name"]: " ".join(r["sql"].split()) for r in
                self.db.execute("SELECT name, sql FROM sqlite_master WHERE type = 'trigger'")}
        for name, sql in TRIGGERS.items():
            if name not in have:
                problems.append(f"trigger {name} is missing (dropped)")
            elif have[name] != " ".join(sql.split()):
                problems.append(f"trigger {name} was altered")
        problems += [f"unexpected trigger {n}" for n in have if n not in TRIGGERS]
        rid = self.registry_id
        heads = {r["audit_id"]: dict(r) for r in self.db.execute("SELECT * FROM heads")}
        rows = self.db.execute(f"SELECT {', '.join(CHAIN_FIELDS)}, prev_hash, row_hash FROM audits ORDER BY id")
        prev, n, hashes, signers, current, handovers = GENESIS, 0, {}, set(), signer, 0
        for r in rows:
            n += 1
            r = dict(r)
            if r["id"] != n:
                problems.append(f"audit ids jump from {n - 1} to {r['id']} (rows deleted or inserted)")
                n = r["id"]
            if r["prev_hash"] != prev:
                problems.append(f"audit {r['id']} does not follow the row before it (prev_hash)")
            h = row_hash(r["prev_hash"] or "", r)
            if h != r["row_hash"]:
                problems.append(f"audit {r['id']} was changed (its hash does not match its fields)")
            hashes[r["id"]] = r["row_hash"]
            prev = r["row_hash"]
            hd = heads.pop(r["id"], None)
            if hd is None:
                problems.append(f"audit {r['id']} has no signed head")
            elif hd["row_hash"] != r["row_hash"] or not verify(hd["public_key"], hd["signature"],
                                                               head_message(rid, r["id"], r["row_hash"])):
                problems.append(f"audit {r['id']}: its signed head does not hold")
            else:
                pk = hd["public_key"]
                signers.add(pk)
                current = current or pk  # the first head pins the log's signer (unless one was given)
                if pk != current:
                    problems.append(f"audit {r['id']}: its head is signed by {pk[:16]}, not by the log's signer "
                                    f"{current[:16]} (no hand-over)")
                elif r["decision"] == HANDOVER:
                    rec = json.loads(r["record"]) if r["record"] else {}
                    new = str(rec.get("new_key", "")) if isinstance(rec, dict) else ""
                    if verify(current, str(rec.get("signature", "")) if isinstance(rec, dict) else "",
                              handover_message(rid, r["id"], current, new)):
                        current, handovers = new, handovers + 1
                    else:
                        problems.append(f"audit {r['id']}: a hand-over its signer did not sign")
        problems += [f"a signed head for audit {a}, which the log no longer holds" for a in sorted(heads)]
        for rc in receipts:
            a = rc.get("audit_id")
            if rc.get("registry_id") != rid:
                problems.append(f"receipt for audit {a} is of another registry ({str(rc.get('registry_id'))[:16]})")
            elif not verify(str(rc.get("public_key")), str(rc.get("signature")),
                            head_message(rid, a, str(rc.get("row_hash")))):
                problems.append(f"receipt for audit {a} is not validly signed")
            elif hashes.get(a) != rc.get("row_hash"):
                problems.append(f"audit {a} of a receipt is missing or changed (rows cut off or rewritten)")
        first = self.db.execute("SELECT public_key FROM heads ORDER BY audit_id LIMIT 1").fetchone()
        return {"registry": str(self.path), "ok": not problems, "rows": n,
                "signer": (signer or (first["public_key"] if first else None) or "")[:16] or None,
                "signers": sorted(x[:16] for x in signers), "handovers": handovers, "problems": problems}

    def audits(self, name: str | None = None, limit: int = 50) -> list[dict[str, Any]]:
        q = ("SELECT a.id, a.at, a.suspect, a.decision, a.sr, json_extract(a.record, '$.evidence.p_value') AS p_value, "
             "a.wic, a.mode, a.verifier, a.report_path, "
             "a.key_digest, m.name AS model FROM audits a LEFT JOIN keys k ON a.key_digest = k.digest "
             "LEFT JOIN models m ON k.model_id = m.id")
        args: tuple = ()
        if name is not None:
            q += " WHERE m.name = ?"
            args = (name,)
        q += " ORDER BY a.id DESC LIMIT ?"
        return [dict(r) for r in self.db.execute(q, (*args, limit))]

    def earlier(self, key_path: str | Path, suspect_id: str) -> int:
        """How many verifications of the suspect ``suspect_id`` (guard.verify.suspect_identity) under the key at
        ``key_path`` the log holds: each was a test, and the next decision counts them."""
        return int(self.db.execute(
            "SELECT COUNT(*) FROM audits WHERE key_digest = ? AND json_extract(record, '$.suspect_id') = ?",
            (key_digest(key_path), suspect_id)).fetchone()[0])

    def audit_record(self, audit_id: int) -> dict[str, Any]:
        r = self.db.execute("SELECT record FROM audits WHERE id = ?", (audit_id,)).fetchone()
        if r is None:
            raise GuardVLAError(f"no audit {audit_id} in {self.path}")
        return json.loads(r["record"])


def _num(v: Any) -> float | None:
    """A float column value (None for a missing, non-numeric or non-finite one: SQLite keeps no NaN)."""
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    return float(v) if ok else None


def _statements(script: str) -> list[str]:
    """Split a migration into statements (a trigger body holds ';' inside BEGIN ... END)."""
    out, cur = [], ""
    for part in script.split(";"):
        cur += part + ";"
        if sqlite3.complete_statement(cur):
            if cur.strip(" \n;"):
                out.append(cur.strip())
            cur = ""
    return out
