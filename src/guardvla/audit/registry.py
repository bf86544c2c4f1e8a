"""The ownership-key registry: protected models, their keys and an append-only log of every verification.

An embedded SQLite file (``--registry``, else ``$GUARDVLA_REGISTRY``, else ``<output_dir>/registry.db``, i.e.
``runs/registry.db``). The schema is versioned with ``PRAGMA user_version`` and migrated forward on open, inside
one write transaction, so two processes opening an old file migrate it once. Writers take the write lock up front (``BEGIN IMMEDIATE``) and wait
for it (busy timeout), and the file runs in WAL mode, so concurrent verifiers and readers are safe. Triggers
refuse any UPDATE or DELETE of the audit log.

A key is identified by the sha256 of its ``checksums.json`` (which covers key.json, thresholds included, and both
trigger modules): a recalibrated key is a new key version of the same model.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import getpass
import json
import os
import socket
import sqlite3
import time
from pathlib import Path
from typing import Any

from guardvla.config import GuardVLAError
from guardvla.io import sha256_file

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


class Registry:
    def __init__(self, path: str | Path | None = None, upto: int = SCHEMA_VERSION):
        """Open (and create or migrate) the registry; ``upto`` stops migrating at that version (tests)."""
        self.path = Path(path) if path is not None else default_path()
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
        """Register a protected model (once) and a key version for it; an already registered key is an error."""
        from guardvla.guard.key import load_key

        key = load_key(key_path)  # refuses a tampered or incomplete key
        if not key.thresholds:
            raise GuardVLAError(f"ownership key {key_path} is not calibrated: run `guardvla calibrate` first")
        digest = key_digest(key_path)
        ck_sha = None
        if checkpoint is not None:
            w = Path(checkpoint) / "model.safetensors"
            if not w.is_file():
                raise GuardVLAError(f"no checkpoint weights at {w}")
            ck_sha = sha256_file(w)
        checksums = (Path(key_path) / "checksums.json").read_text()
        th = {k: v for k, v in key.thresholds.items() if k != "reference_histogram"}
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
            self.db.execute("INSERT INTO keys (model_id, path, digest, checksums, thresholds, created_at) "
                            "VALUES (?,?,?,?,?,?)", (mid, str(Path(key_path).resolve()), digest, checksums,
                                                     json.dumps(th), _now()))
        return self.show(name)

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
            "SELECT id, path, digest, thresholds, created_at FROM keys WHERE model_id = ? ORDER BY id", (m["id"],))]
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
        return Path(k["path"])

    # --- the audit log ----------------------------------------------------------------------------------------
    def log_audit(self, record: dict[str, Any], key_path: str | Path, report_path: str | Path | None = None) -> int:
        """Append one verification (its full result record) to the log; returns its id."""
        try:
            verifier = f"{getpass.getuser()}@{socket.gethostname()}"
        except Exception:
            verifier = socket.gethostname()
        with self._write():
            return int(self.db.execute(
                "INSERT INTO audits (at, key_digest, key_path, suspect, decision, sr, wic, record, report_path, mode, "
                "verifier) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                (_now(), key_digest(key_path), str(Path(key_path).resolve()), str(record["suspect"]),
                 str(record["decision"]), record.get("sr"), record.get("wic"), json.dumps(record),
                 str(report_path) if report_path else None, record.get("mode", "local"), verifier)).lastrowid)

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

    def audit_record(self, audit_id: int) -> dict[str, Any]:
        r = self.db.execute("SELECT record FROM audits WHERE id = ?", (audit_id,)).fetchone()
        if r is None:
            raise GuardVLAError(f"no audit {audit_id} in {self.path}")
        return json.loads(r["record"])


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
