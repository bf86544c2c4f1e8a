"""Commitments (guard/commitment.py): a round trip, and each way one fails to support a claim."""

import dataclasses
import datetime as dt
import json
import secrets

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from guardvla.errors import GuardVLAError
from guardvla.guard import commitment as C
from guardvla.signing import Identity

T0 = dt.datetime(2026, 12, 25, 10, 0, tzinfo=dt.timezone.utc)


@pytest.fixture
def release(tmp_path):
    folder = tmp_path / "released"
    folder.mkdir()
    (folder / "model.safetensors").write_bytes(secrets.token_bytes(256))
    return folder


@pytest.fixture
def made(release, tmp_path):
    keys = [secrets.token_hex(16) for _ in range(3)]
    c = C.commit(keys, release, Identity.generate(), now=T0)
    return keys, C.save(c, tmp_path / "commitment.json")


def test_a_commitment_round_trips_and_supports_its_keys(made):
    keys, path = made
    c = C.load(path)
    assert c == C.load(C.save(c, path)) and c.signed()
    assert all(c.problems(k) == [] for k in keys)
    assert c.problems(keys[0], suspect_seen=T0 + dt.timedelta(days=1)) == []
    assert c.digest in c.line() and "3 imprint key(s)" in c.line() and not any(k in path.read_text() for k in keys)


def test_a_tampered_commitment_is_refused(made):
    keys, path = made
    d = json.loads(path.read_text())
    d["committed_at"] = "2020-01-01T00:00:00+00:00"  # back-dated after signing
    path.write_text(json.dumps(d))
    assert any("signature does not hold" in p for p in C.load(path).problems(keys[0]))


def test_a_commitment_for_another_key_or_after_the_suspect_is_refused(made):
    keys, path = made
    c = C.load(path)
    (why,) = c.problems(secrets.token_hex(16))
    assert "another key" in why and "\n" not in why
    (why,) = c.problems(keys[1], suspect_seen=T0 - dt.timedelta(hours=1))
    assert "not before the suspect was first seen" in why
    assert c.problems(keys[1], suspect_seen=T0) != []  # the same second is not before
    assert "no imprint key" in c.problems(None)[0]


@pytest.mark.parametrize("text, message", [
    ("{", "not valid JSON"), ("[1]", "not an object"), ('{"format": "x"}', "unknown format"),
    (json.dumps({"format": C.FORMAT}), "has no imprint_keys"),
    (json.dumps({"format": C.FORMAT, "imprint_keys": ["ab"], "weights_sha256": "", "committed_at": "2026-01-01",
                 "signer": "", "signature": ""}), "sha256 hex digests"),
    (json.dumps({"format": C.FORMAT, "imprint_keys": [], "weights_sha256": "", "committed_at": "yesterday",
                 "signer": "", "signature": ""}), "not an ISO-8601")])
def test_bad_commitment_files_are_refused_on_one_line(tmp_path, text, message):
    p = tmp_path / "c.json"
    p.write_text(text)
    with pytest.raises(GuardVLAError, match=message) as e:
        C.load(p)
    assert "\n" not in str(e.value)


def test_commit_needs_keys_and_weights(tmp_path, release):
    with pytest.raises(GuardVLAError, match="at least one imprint key"):
        C.commit([], release, Identity.generate())
    with pytest.raises(GuardVLAError, match="no released weights"):
        C.commit(["ab"], tmp_path, Identity.generate())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])  # read only
@given(field=st.sampled_from(["imprint_keys", "weights_sha256", "committed_at", "signer", "signature", "algorithm"]),
       value=st.one_of(st.none(), st.integers(), st.text(max_size=8), st.lists(st.text(max_size=64), max_size=2)))
def test_a_generated_change_is_refused_or_breaks_the_signature(made, field, value):
    keys, path = made
    d = json.loads(path.read_text())
    if d.get(field) == value:
        return
    d[field] = value
    try:
        c = C.Commitment.from_dict(d)
    except GuardVLAError as e:
        assert "\n" not in str(e)
        return
    assert c.problems(keys[0]) != []


def test_protect_commits_the_release_and_verify_reports_it(causal_smoke_demo, causal_smoke_cfg, tmp_path):
    """The demo's protect stage commits the release's imprint keys as soon as the watermarked model exists; the
    key carries the commitment through calibration, and verify's record says it supports the claim. A copy of
    the key without it, or asked about a suspect seen before it, says why not."""
    import shutil
    from pathlib import Path

    from guardvla.cli.main import main
    from guardvla.guard.key import load_key
    from guardvla.guard.verify import verify

    out = Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name
    key = load_key(out / "key")
    run_c, key_c = C.load(out / C.FILE), C.load(key.commitment_path)
    assert run_c == key_c and run_c.problems(key.imprint_key) == []
    src = out / "models" / "watermarked" / "final"
    v, _ = verify(src, key, causal_smoke_cfg)
    assert v.details["commitment"]["supports_claim"] and v.details["commitment"]["digest"] == run_c.digest
    assert not any(w.startswith("commitment:") for w in v.warnings)
    early = run_c.time - dt.timedelta(days=1)
    v, _ = verify(src, key, causal_smoke_cfg, suspect_seen=early)
    assert v.details["commitment"]["predates_suspect"] is False and not v.details["commitment"]["supports_claim"]
    assert any("not before the suspect was first seen" in w for w in v.warnings)

    bare = shutil.copytree(out / "key", tmp_path / "key")
    (bare / C.FILE).unlink()
    v, _ = verify(src, load_key(bare), causal_smoke_cfg)
    assert not v.details["commitment"]["present"] and any("no prior commitment" in w for w in v.warnings)
    assert main(["key", "commit", str(bare), "--model", str(src)]) == 0  # the owner commits (now): it holds again
    assert C.load(bare / C.FILE).problems(key.imprint_key) == []


def test_a_release_of_three_keys_decides_at_alpha_over_three(causal_smoke_demo, causal_smoke_cfg, tmp_path):
    import shutil
    from pathlib import Path

    from guardvla.cli.main import main
    from guardvla.guard.key import load_key
    from guardvla.guard.verdict import decide
    from guardvla.guard.verify import verify

    out = Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name
    folder = shutil.copytree(out / "key", tmp_path / "key")
    others = tmp_path / "other-keys.txt"
    others.write_text(f"{secrets.token_hex(16)}\n{secrets.token_hex(16)}\n")
    src = out / "models" / "watermarked" / "final"
    assert main(["key", "commit", str(folder), "--model", str(src), "--imprint-keys", str(others)]) == 0
    key = load_key(folder)
    v, _ = verify(src, key, causal_smoke_cfg)
    assert v.details["tests_counted"] == 3 and v.details["level"] == pytest.approx(key.evidence.alpha / 3)
    assert v.decision == decide(v.sr, v.tau_sr, p_value=v.p_value, alpha=key.evidence.alpha / 3)
    assert "3 test(s) counted" in v.rule


# --- RFC 3161 timestamps, against the tests' own authority (tests/tsa.py) ---------------------------------------

def test_a_timestamp_from_the_tests_authority_verifies_and_one_over_another_hash_does_not():
    import hashlib

    from tsa import Authority, certificate

    from guardvla import timestamp as TS

    digest, other = hashlib.sha256(b"a commitment").digest(), hashlib.sha256(b"another").digest()
    with Authority() as tsa:
        token = TS.stamp(digest, tsa.url)
        st = TS.check(token, digest, [tsa.cert_pem])
        assert st.trusted and st.authority == "CN=GuardVLA test TSA" and abs(
            (st.time - dt.datetime.now(dt.timezone.utc)).total_seconds()) < 60
        assert not TS.check(token, digest).trusted  # its own certificate alone: signed, but not trusted
        _, stranger = certificate("another TSA")
        from cryptography.hazmat.primitives import serialization
        assert not TS.check(token, digest, [stranger.public_bytes(serialization.Encoding.PEM)]).trusted
        with pytest.raises(GuardVLAError, match="covers another hash"):
            TS.check(token, other, [tsa.cert_pem])
        with pytest.raises(GuardVLAError, match="covers another hash"):  # the authority stamped another digest
            TS.check(TS.stamp(other, tsa.url), digest, [tsa.cert_pem])
        tsa.refuse = True
        with pytest.raises(GuardVLAError, match="refused the request"):
            TS.stamp(digest, tsa.url)


def test_a_timestamp_issued_by_a_trusted_authority_is_trusted():
    import hashlib

    from cryptography.hazmat.primitives import serialization
    from tsa import Authority, certificate

    from guardvla import timestamp as TS

    ca_key, ca = certificate("test root")
    issued = certificate("issued TSA", issuer_key=ca_key, issuer_name=ca.subject)
    digest = hashlib.sha256(b"x").digest()
    with Authority(key_cert=issued) as tsa:
        token = TS.stamp(digest, tsa.url)
    assert TS.check(token, digest, [ca.public_bytes(serialization.Encoding.PEM)]).trusted


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_changed_timestamp_token_is_refused_on_one_line(data):
    import hashlib

    from tsa import Authority

    from guardvla import timestamp as TS

    digest = hashlib.sha256(b"y").digest()
    global _TOKEN
    if "_TOKEN" not in globals():
        with Authority() as tsa:
            _TOKEN = (TS.stamp(digest, tsa.url), tsa.cert_pem)
    token, pem = _TOKEN
    i = data.draw(st.integers(0, len(token) - 1))
    bit = data.draw(st.integers(0, 7))
    changed = bytearray(token)
    changed[i] ^= 1 << bit
    try:
        st_ = TS.check(bytes(changed), digest, [pem])
    except GuardVLAError as e:
        assert "\n" not in str(e)
        return
    # a few bytes (e.g. inside the certificate's unsigned parts) may change without breaking the signature; then
    # the time and the signer's verdict must be what the authority signed
    assert st_.time == TS.check(token, digest, [pem]).time


def test_a_trusted_timestamp_dates_the_commitment_and_a_broken_one_is_a_problem(made):
    from tsa import Authority

    keys, path = made
    c = C.load(path)  # committed_at T0 by the owner's clock
    with Authority(clock=lambda: T0 + dt.timedelta(hours=2)) as tsa:
        s = c.stamped(tsa.url)
        pem = tsa.cert_pem
    assert s.digest == c.digest and C.load(C.save(s, path)) == s  # the stamp is outside the signed body
    seen = T0 + dt.timedelta(hours=1)  # after the owner's time, before the authority's
    assert s.problems(keys[0], seen) == []  # the authority not trusted: the owner's clock dates it
    assert "not before the suspect" in s.problems(keys[0], seen, (pem,))[0]  # trusted: the authority's time
    assert s.problems(keys[0], T0 + dt.timedelta(hours=3), (pem,)) == []
    assert c.problems(keys[0], seen) == []  # unstamped, the owner's clock dates it
    at, source = s.dated((pem,))
    assert at == T0 + dt.timedelta(hours=2) and "trusted authority" in source
    assert "not checked against a trusted certificate" in s.dated()[1] and s.dated()[0] == T0
    rec = C.status(path, keys[0], None, (pem,))
    assert rec["supports_claim"] and rec["dated_at"] == at.isoformat() and rec["timestamp_authority"]
    other = C.commit(keys, path.parent / "released", Identity.generate(), now=T0)  # another digest
    moved = dataclasses.replace(other, tsa_url=s.tsa_url, tsa_token=s.tsa_token)  # a stamp moved onto it
    assert any("covers another hash" in p for p in moved.problems(keys[0]))


def test_key_commit_stamps_an_existing_commitment_without_re_dating_it(causal_smoke_demo, causal_smoke_cfg,
                                                                         tmp_path, capsys):
    import shutil
    from pathlib import Path

    from tsa import Authority

    from guardvla.cli.main import main

    out = Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name
    folder = shutil.copytree(out / "key", tmp_path / "key")
    before = C.load(folder / C.FILE)
    src = out / "models" / "watermarked" / "final"
    with Authority() as tsa:
        assert main(["key", "commit", str(folder), "--model", str(src), "--tsa", tsa.url]) == 0
        pem = tsa.cert_pem
    after = C.load(folder / C.FILE)
    assert after.committed_at == before.committed_at and after.digest == before.digest and after.tsa_token
    assert after.stamp((pem,)).trusted and "timestamp" in capsys.readouterr().out
    assert main(["key", "commit", str(folder), "--model", str(src), "--tsa", "http://127.0.0.1:9/none",
                 "--tsa-timeout", "2"]) == 2  # no authority there: one line, the commitment kept
    assert C.load(folder / C.FILE) == after


def test_repeated_verifications_of_one_suspect_are_counted(causal_smoke_demo, causal_smoke_cfg, tmp_path):
    import shutil
    from pathlib import Path

    from guardvla.cli.main import main
    from guardvla.ledger import Registry

    out = Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name
    src = out / "models" / "watermarked" / "final"
    renamed = shutil.copytree(src, tmp_path / "renamed" / "final")  # the same weights under another name
    db = tmp_path / "registry.db"
    common = ["--preset", "smoke", "--set", f"output_dir={causal_smoke_cfg.output_dir}", "--set",
              f"cache_dir={causal_smoke_cfg.cache_dir}", "--key", str(out / "key"), "--registry", str(db),
              "--no-progress"]
    records = []
    for i, s in enumerate((src, renamed, src)):
        assert main(["verify", "--suspect", str(s), "--out", str(tmp_path / f"v{i}"), *common]) == 0
        records.append(json.loads((tmp_path / f"v{i}" / "result.json").read_text()))
    assert [r["tests_breakdown"]["earlier_verifications"] for r in records] == [0, 1, 2]
    assert [r["tests_counted"] for r in records] == [1, 2, 3]
    assert records[2]["level"] == pytest.approx(records[0]["level"] / 3)
    with Registry(db) as reg:
        assert reg.earlier(out / "key", records[0]["suspect_id"]) == 3
        assert reg.earlier(out / "key", "sha256:" + "0" * 64) == 0


def test_a_forged_key_finds_its_p_but_verify_never_says_copy(causal_smoke_demo, causal_smoke_cfg, tmp_path):
    """benchmarks/forgery.py's search, at a level a test can reach (alpha 0.05 written into a copy of the key):
    the forger reaches p <= alpha on an innocent model, and verify answers INCONCLUSIVE (never COPY) with no
    commitment, with the forger's commitment made after the suspect, and with the owner's commitment copied in
    (CRASHED where the smoke preset's innocent fails the benign gate: no claim either way)."""
    import shutil
    from pathlib import Path

    from guardvla.experiments import forgery
    from guardvla.guard.key import load_key

    out = Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name
    key = load_key(out / "key")
    key.meta["evidence"] = {**key.meta["evidence"], "alpha": 0.05}
    owner = key.save(tmp_path / "owner-key", Identity.generate())
    shutil.copy2(out / "key" / C.FILE, owner / C.FILE)
    row = forgery.forge(causal_smoke_cfg, owner, "heldout-clean-1", 0.05, 20_000, tmp_path / "forged")
    s = row["search"]
    assert s["reached"] and s["p_value"] <= 0.05 and s["draws"] <= 20_000 and "imprint_key" not in s
    for case, v in row["verify"].items():
        assert v["p_value"] == pytest.approx(s["p_value"], rel=1e-6), case  # verify reads what the forger read
        assert v["p_value"] <= v["level"] and not v["commitment_supports_claim"], case  # the forgery "works"
        # and still no claim: INCONCLUSIVE where the benign gate passes (the smoke preset's innocents crash it)
        assert v["decision"] == ("INCONCLUSIVE" if v["sr"] >= v["tau_sr"] else "CRASHED"), case
    assert any("another key" in p for p in row["verify"]["owner_commitment_copied"]["commitment_problems"])
    assert any("not before the suspect" in p
               for p in row["verify"]["forger_commitment_after_suspect"]["commitment_problems"])
    assert row["forged_commitment_digest"] != C.load(owner / C.FILE).digest
