"""Tamper evidence: the audit log's hash chain and signed heads, signed keys, thresholds in range."""

from __future__ import annotations

import json
import math
import shutil
import sqlite3
from pathlib import Path

import pytest

from guardvla.config import GuardVLAError


def _key_checkpoint():
    import guardvla.models
    from guardvla.models import from_pretrained

    return from_pretrained(next((Path(guardvla.models.__file__).parents[1] / "assets" / "task").glob("*/final")))


@pytest.fixture(scope="module")
def signed_key(tmp_path_factory):
    """A calibrated, signed key on the shipped task model's interface (random trigger modules)."""
    from guardvla.runconfig.guard import CotrainConfig
    from guardvla.guard.key import OwnershipKey
    from guardvla.models.base import architecture
    from guardvla.guard.trigger import new_trigger_modules

    model = _key_checkpoint()
    p_t, h_c = new_trigger_modules(model.vision.out_dim, model.cfg.projector_hidden, model.cfg.hidden_size,
                                   CotrainConfig())
    meta = {"owner_secret": "010101", "carrier": "stego-residual", "carrier_config": {"_type": "StegoResidualConfig"},
            "views": ["image_third"], "cotrain": CotrainConfig().to_dict(), "architecture": architecture(model),
            "cotrain_models": {}, "thresholds": {"tau_wic": 0.5, "p_min": 0.5, "delta_sr": 0.05, "null_wics": [0.1],
                                                 "reference_histogram": [1]}}
    return OwnershipKey(meta, p_t, h_c).save(tmp_path_factory.mktemp("k") / "key")


def _recompute_checksums(folder: Path) -> None:
    from guardvla.guard.key import FILES
    from guardvla.io import sha256_file

    (folder / "checksums.json").write_text(json.dumps({f: sha256_file(folder / f) for f in FILES}))


def _edit_thresholds(folder: Path, **changes) -> None:
    meta = json.loads((folder / "key.json").read_text())
    meta["thresholds"].update(changes)
    (folder / "key.json").write_text(json.dumps(meta))


def test_signed_key_loads_and_names_its_signer(signed_key):
    from guardvla.guard.key import check_key, load_key
    from guardvla.signing import Identity

    key = load_key(signed_key, require_signed=True)
    assert key.signer == Identity.load().public_hex
    rep = check_key(signed_key)
    assert rep["ok"] and rep["signer"] == key.signer and not rep["problems"]


@pytest.mark.parametrize("tamper", ["threshold-resigned-checksums", "swapped-weights", "unsigned", "other-signer",
                                    "garbage-signature"])
def test_tampered_keys_are_refused(signed_key, tmp_path, tamper):
    from guardvla.guard.key import load_key, sign_key
    from guardvla.signing import Identity

    k = Path(shutil.copytree(signed_key, tmp_path / "k"))
    if tamper == "threshold-resigned-checksums":  # an edited threshold, checksums recomputed: the signature fails
        _edit_thresholds(k, tau_wic=0.01)
        _recompute_checksums(k)
        match = "signature does not hold"
    elif tamper == "swapped-weights":  # another key's projector, checksums recomputed
        from safetensors.torch import load_file, save_file

        sd = {n: t + 0.1 for n, t in load_file(str(k / "trigger_projector.safetensors")).items()}
        save_file(sd, str(k / "trigger_projector.safetensors"))
        _recompute_checksums(k)
        match = "signature does not hold"
    elif tamper == "unsigned":  # the signature dropped with the edit
        _edit_thresholds(k, tau_wic=0.01)
        _recompute_checksums(k)
        (k / "signature.json").unlink()
        match = "not signed"
    elif tamper == "garbage-signature":
        (k / "signature.json").write_text('{"algorithm": "ed25519", "public_key": "zz", "signature": 5}')
        match = "signature.json: public_key: string should match"  # its schema (guardvla/schema.py)
    else:  # an edit re-signed by someone else: the signature holds, but the signer differs
        _edit_thresholds(k, tau_wic=0.01)
        _recompute_checksums(k)
        other = Identity.generate()
        sign_key(k, other)
        assert load_key(k, require_signed=True).signer == other.public_hex != Identity.load().public_hex
        from guardvla.cli.main import main

        assert main(["key", "verify", str(k), "--signer", Identity.load().public_hex]) == 1
        return
    with pytest.raises(GuardVLAError, match=match):
        load_key(k, require_signed=True)
    from guardvla.cli.main import main

    assert main(["key", "verify", str(k)]) == 1


@pytest.mark.parametrize("value", [0.0, -5.0, math.nan, 7.0, "0.5", None])
def test_out_of_range_thresholds_are_refused_even_when_signed(signed_key, tmp_path, value):
    from guardvla.guard.key import load_key, sign_key

    k = Path(shutil.copytree(signed_key, tmp_path / "k"))
    meta = json.loads((k / "key.json").read_text())
    meta["thresholds"]["tau_wic"] = value
    (k / "key.json").write_text(json.dumps(meta))  # NaN is written as NaN: json reads it back
    _recompute_checksums(k)
    sign_key(k)
    with pytest.raises(GuardVLAError, match="bad thresholds or fields: thresholds.tau_wic"):
        load_key(k)


def test_registry_pins_the_signer_and_a_folder_cannot_shadow_a_name(signed_key, tmp_path, monkeypatch, capsys):
    from guardvla.ledger import Registry
    from guardvla.cli.guard import resolve_key
    from guardvla.guard.key import sign_key
    from guardvla.signing import Identity

    db = tmp_path / "r.db"
    with Registry(db) as reg:
        reg.add("m", signed_key)
        v2 = Path(shutil.copytree(signed_key, tmp_path / "v2"))
        _edit_thresholds(v2, tau_wic=0.6)
        _recompute_checksums(v2)
        sign_key(v2, Identity.generate())  # a new version, signed by another than the model's owner
        with pytest.raises(GuardVLAError, match="only its owner adds key versions"):
            reg.add("m", v2)
        sign_key(v2)  # the owner's own new version is taken
        assert reg.add("m", v2)["keys"][-1]["signer"] == Identity.load().public_hex
        unsigned = Path(shutil.copytree(signed_key, tmp_path / "u"))
        (unsigned / "signature.json").unlink()
        with pytest.raises(GuardVLAError, match="not signed"):
            reg.add("n", unsigned)
    monkeypatch.chdir(tmp_path)
    assert resolve_key("m", db) == v2.resolve()
    (tmp_path / "m").mkdir()  # a folder named like the registered model
    with pytest.raises(GuardVLAError, match="both a registered model and a folder"):
        resolve_key("m", db)
    assert resolve_key("./m", db) == Path("./m")


def _attacker(db: Path) -> sqlite3.Connection:
    """A plain sqlite3 connection: what anyone with write access to the file has."""
    return sqlite3.connect(str(db), isolation_level=None)


def test_replace_and_insert_below_the_head_are_refused_by_the_triggers(tmp_path):
    from guardvla_fuzz.harness import audit_log

    db, receipts = audit_log(tmp_path)
    from guardvla.ledger import Registry

    with Registry(db) as reg:
        assert reg.verify_log(receipts)["ok"]
    a = _attacker(db)
    for sql in ("REPLACE INTO audits (id, at, key_digest, key_path, suspect, decision, record) VALUES "
                "(1, 'x', 'd', 'k', 's0', 'COPY', '{}')",
                "INSERT OR REPLACE INTO audits (id, at, key_digest, key_path, suspect, decision, record) VALUES "
                "(2, 'x', 'd', 'k', 's1', 'COPY', '{}')",
                "INSERT INTO audits (at, key_digest, key_path, suspect, decision, record) VALUES "
                "('x', 'd', 'k', 's', 'COPY', '{}')",
                "UPDATE audits SET decision = 'COPY' WHERE id = 1", "DELETE FROM audits WHERE id = 5",
                "DELETE FROM heads", "REPLACE INTO heads (audit_id, row_hash, public_key, signature, at) VALUES "
                "(1, 'h', 'p', 's', 'x')"):
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            a.execute(sql)


WANT = {"replace": "audit 1 was changed", "delete-middle": "ids jump", "dropped-trigger": "audits_no_update is missing",
        "altered-trigger": "audits_no_delete was altered", "reorder": "audit 2 was changed",
        "rehash-chain": "signed head does not hold", "append-forged": "audit 6 has no signed head",
        "cut-tail": "audit 5 of a receipt is missing"}


def test_every_log_attack_has_its_expected_problem():
    from guardvla_fuzz.harness import LOG_ATTACKS

    assert set(WANT) == set(LOG_ATTACKS)


@pytest.mark.parametrize("attack", sorted(WANT))
def test_audit_verify_detects_tampering(tmp_path, attack):
    from guardvla.ledger import Registry
    from guardvla_fuzz.harness import LOG_ATTACKS, audit_log, tamper

    db, receipts = audit_log(tmp_path)
    tamper(db, attack)
    with Registry(db) as reg:
        if LOG_ATTACKS[attack][3]:  # a cut tail leaves a shorter valid log: only a receipt shows it
            assert reg.verify_log()["ok"]
        rep = reg.verify_log([receipts[-1]] if LOG_ATTACKS[attack][3] else [])
    assert not rep["ok"] and WANT[attack] in " | ".join(rep["problems"])


def test_audit_verify_on_the_command_line(tmp_path):
    from guardvla.cli.main import main
    from guardvla_fuzz.harness import audit_log, tamper

    db, receipts = audit_log(tmp_path)
    rc = tmp_path / "receipt.json"
    rc.write_text(json.dumps(receipts[4]))
    assert main(["audit", "verify", "--registry", str(db), "--receipt", str(rc)]) == 0
    tamper(db, "cut-tail")
    assert main(["audit", "verify", "--registry", str(db), "--receipt", str(rc)]) == 1
    assert main(["audit", "verify", "--registry", str(db), "--receipt", str(tmp_path / "nope.json")]) == 2
    assert main(["audit", "verify", "--registry", str(tmp_path / "none.db")]) == 2
    assert not (tmp_path / "none.db").exists()  # read-only commands never create a registry


def test_a_head_signed_by_a_second_identity_fails_audit_verify_without_signer(tmp_path):
    """The first head pins the log's signer: a later head by anyone else fails `audit verify` with no --signer,
    unless the signer handed the log over; a hand-over by anyone else counts for nothing."""
    import json as _json

    from guardvla.cli.main import main
    from guardvla.ledger import GENESIS, HANDOVER, Registry, head_message, row_hash
    from guardvla.signing import Identity

    db = tmp_path / "registry.db"
    owner, other = Identity.generate(), Identity.generate()
    with Registry(db) as reg:
        reg.hand_over(owner.public_hex, owner)  # row 1: signed by the owner (pins it), hands to itself
        with pytest.raises(GuardVLAError, match="only its signer hands it over"):
            reg.hand_over(other.public_hex, other)  # not the signer
        rid = reg.registry_id
        last = reg.db.execute("SELECT id, row_hash FROM audits ORDER BY id DESC").fetchone()
        row = {"id": last["id"] + 1, "at": "2026-12-25T00:00:00+00:00", "key_digest": "", "key_path": "",
               "suspect": "s", "decision": "COPY", "sr": None, "wic": None, "record": "{}", "report_path": None,
               "mode": "local", "verifier": "x"}
        h = row_hash(last["row_hash"], row)  # a valid chain link, its head signed by the second identity
        from guardvla.ledger import CHAIN_FIELDS
        reg.db.execute(f"INSERT INTO audits ({', '.join(CHAIN_FIELDS)}, prev_hash, row_hash) VALUES "
                       f"({', '.join('?' * (len(CHAIN_FIELDS) + 2))})", (*[row[f] for f in CHAIN_FIELDS],
                                                                           last["row_hash"], h))
        reg.db.execute("INSERT INTO heads VALUES (?,?,?,?,?)", (row["id"], h, other.public_hex,
                                                                other.sign(head_message(rid, row["id"], h)), "t"))
        rep = reg.verify_log()
    assert not rep["ok"] and any("not by the log's signer" in p for p in rep["problems"]), rep
    assert main(["audit", "verify", "--registry", str(db)]) == 1

    db2 = tmp_path / "handed.db"  # the same, but the owner hands the log to the second identity first
    with Registry(db2) as reg:
        reg.hand_over(other.public_hex, owner)
        reg.hand_over(owner.public_hex, other)  # and back: each hand-over by the signer of its time
        rep = reg.verify_log()
        assert rep["ok"] and rep["handovers"] == 2 and rep["signer"] == owner.public_hex[:16], rep
        assert reg.log_signer() == owner.public_hex
    assert GENESIS and HANDOVER == "HANDOVER" and _json


@pytest.mark.parametrize("damage", ["drop-heads", "zero-4k", "empty"])
def test_a_damaged_registry_gets_a_verdict_and_reads_never_write(tmp_path, capsys, damage):
    from guardvla.cli.main import main
    from guardvla.ledger import Registry
    from guardvla.signing import Identity

    db = tmp_path / "registry.db"
    ident = Identity.generate()
    with Registry(db) as reg:
        for _ in range(3):
            reg.hand_over(ident.public_hex, ident)
        reg.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    if damage == "drop-heads":
        import sqlite3
        con = sqlite3.connect(db)
        con.execute("DROP TABLE heads")
        con.commit()
        con.close()
    elif damage == "zero-4k":
        raw = bytearray(db.read_bytes())
        raw[4096:8192] = bytes(4096)
        db.write_bytes(bytes(raw))
    else:
        db.write_bytes(b"")
    before = db.read_bytes()
    for argv in (["audit", "verify"], ["audit", "log"], ["registry", "list"]):
        code = main([*argv, "--registry", str(db)])
        out, err = capsys.readouterr()
        assert "Traceback" not in err and (code != 2 or "\n" not in err.strip()), (argv, out, err)
        if argv[1] == "verify":  # a verdict: damaged (exit 1), or the file refused on one line (exit 2)
            assert code == 2 or code == 1 and ("damaged" in out or "missing" in out), (out, err)
    assert db.read_bytes() == before  # no read command wrote to the file
