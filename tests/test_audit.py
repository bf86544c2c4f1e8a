"""Remote auditing over loopback and the ownership-key registry: the wire format, the server's guards, remote
against local verification, registry migrations and concurrent writers."""

from __future__ import annotations

import json
import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from guardvla.audit import protocol as P
from guardvla.config import GuardVLAError
from guardvla.guard.verdict import COPY, Verdict

TOKEN = "test-token-0123456789"


def _task_checkpoint() -> Path:
    import guardvla.models

    return next((Path(guardvla.models.__file__).parents[1] / "assets" / "task").glob("*/final"))


def _obs(b=3, side=96, seed=0):
    g = np.random.default_rng(seed)
    return (g.integers(0, 256, (b, 2, side, side, 3), dtype=np.uint8), g.normal(size=(b, 4)).astype(np.float32),
            ["close the drawer"] * b)


# --- the wire format ------------------------------------------------------------------------------------------
arrays = st.sampled_from(["uint8", "int64", "float32", "float64", "bool"]).flatmap(
    lambda dt: st.lists(st.integers(0, 4), min_size=0, max_size=4).map(
        lambda shape: np.random.default_rng(len(shape)).integers(0, 100, shape).astype(dt)))


@settings(max_examples=60, deadline=None)
@given(arrays)
def test_arrays_round_trip(a):
    back = P.decode(P.encode({"x": a}))["x"]
    assert back.dtype == a.dtype and back.shape == a.shape and np.array_equal(back, a)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=256))
def test_decoder_rejects_arbitrary_bytes_with_a_protocol_error(data):
    try:
        out = P.decode(data)
    except P.ProtocolError as e:
        assert str(e)
    else:
        assert isinstance(out, dict)


msg_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**40, 2**40) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8) | st.binary(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6) | st.sampled_from(
        ["__ndarray__", "dtype", "shape"]), kids, max_size=4), max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(msg_values)
def test_decoder_accepts_or_names_the_problem_for_any_msgpack_value(obj):
    try:
        out = P.decode(msgpack.packb(obj, use_bin_type=True))
    except P.ProtocolError as e:
        assert e.code in ("bad_request", "non_finite") and str(e)
    else:
        assert isinstance(out, dict)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(0, 5), min_size=1, max_size=3), st.integers(-3, 3))
def test_decoder_refuses_arrays_whose_bytes_do_not_fit_their_shape(shape, extra):
    n = int(np.prod(shape)) * 4 + extra
    msg = msgpack.packb({"x": {"__ndarray__": b"\0" * max(n, 0), "dtype": "float32", "shape": shape}})
    if extra == 0 or n < 0:
        if n >= 0:
            assert P.decode(msg)["x"].shape == tuple(shape)
        return
    with pytest.raises(P.ProtocolError, match="bytes for shape"):
        P.decode(msg)


def test_decoder_errors_name_the_field():
    with pytest.raises(P.ProtocolError, match=r"message.args.v: contains NaN") as e:
        P.decode(P.encode({"args": {"v": np.array([1.0, np.nan], np.float32)}}))
    assert e.value.code == "non_finite"
    with pytest.raises(P.ProtocolError, match="dtype 'complex64'"):
        P.decode(msgpack.packb({"x": {"__ndarray__": b"\0" * 8, "dtype": "complex64", "shape": [1]}}))
    with pytest.raises(P.ProtocolError, match="must be a map"):
        P.decode(msgpack.packb([1, 2]))
    with pytest.raises(P.ProtocolError, match="binary msgpack"):
        P.decode("text")


# --- the server's guards -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def server():
    from guardvla.audit.server import ServerConfig, build_server

    events: list[dict] = []
    srv = build_server(_task_checkpoint(), {TOKEN: "tester"},
                       ServerConfig(port=0, max_request_bytes=400_000, max_batch=16), log_event=events.append).start()
    srv.events = events
    yield srv
    srv.stop()


def test_server_calls_match_the_local_model(server):
    from guardvla.audit.client import RemoteSuspect
    from guardvla.audit.suspect import LocalSuspect, suspect_trigger_scores
    from guardvla.runconfig.guard import CotrainConfig
    from guardvla.guard.trigger import Frames, new_trigger_modules, trigger_scores
    from guardvla.models import from_pretrained

    model = from_pretrained(_task_checkpoint())
    images, proprio, ins = _obs(20)  # 20 > max_batch 16: the client splits
    with RemoteSuspect(server.url, TOKEN) as rs:
        assert rs.architecture()["family"] == model.family
        assert np.allclose(rs.act(images, proprio, ins), LocalSuspect(model).act(images, proprio, ins), atol=1e-6)
        torch.manual_seed(0)
        p_t, h_c = new_trigger_modules(model.vision.out_dim, model.cfg.projector_hidden, model.cfg.hidden_size,
                                       CotrainConfig())
        remote = suspect_trigger_scores(rs, p_t, h_c, images, proprio, ins)
        with torch.no_grad():  # the behaviour-level trigger mode: the suspect's own head on P_t's tokens
            tokens = p_t(rs.vision(images)).float()
            np.testing.assert_allclose(rs.act_tokens(tokens, proprio, ins),
                                       LocalSuspect(model).act_tokens(tokens, proprio, ins), atol=1e-5)
    frames = Frames(torch.from_numpy(images).permute(0, 1, 4, 2, 3).contiguous(),
                    model.normalizer.normalize_proprio(torch.from_numpy(proprio)).float(), ins)
    assert np.allclose(remote, trigger_scores(model, p_t, h_c, frames), atol=1e-6)


def test_server_rejects_bad_requests_and_keeps_serving(server):
    from guardvla.audit.client import AuditClient

    with pytest.raises(GuardVLAError, match="HTTP 401"):
        AuditClient(server.url, "wrong-token-0123456789")
    images, proprio, ins = _obs(2)
    c = AuditClient(server.url, TOKEN)
    bad = {
        b"\xc1\xff": "not a msgpack message",
        P.encode([1, 2]): "must be a map",
        P.request(1, "weights"): "unknown method 'weights'",
        P.request(2, "act", images=images[:, :1], proprio=proprio, instructions=ins): "expected uint8 \\(B, 2",
        P.request(3, "act", images=images, proprio=proprio[:1], instructions=ins): "args.proprio: expected",
        P.request(4, "act", images=images, proprio=proprio, instructions=["x"]): "list of 2 strings",
        P.request(5, "act", images=images, proprio=np.full((2, 4), np.nan, np.float32), instructions=ins): "NaN",
        P.request(6, "vision", images=np.zeros((17, 2, 8, 8, 3), np.uint8)): "batch of 17 outside",
        P.request(7, "llm", visual_tokens=np.zeros((2, 3, 5), np.float32), proprio=proprio, instructions=ins):
            "visual_tokens: expected",
        P.request(9, "act_tokens", visual_tokens=np.zeros((2, 3, 5), np.float32), proprio=proprio,
                  instructions=ins): "visual_tokens: expected",
    }
    for data, match in bad.items():
        rep = c.send_raw(data)
        assert rep["ok"] is False and rep["error"]["message"], rep
        assert re.search(match, rep["error"]["message"]), (match, rep["error"])
    assert c.call("act", images=images, proprio=proprio, instructions=ins)["actions"].shape == (2, 8, 7)
    # a frame over max_request_bytes is refused by the websocket layer before it is read: only that connection
    # closes, with a named reason
    with pytest.raises(GuardVLAError, match="closed the connection \\(code 1009 frame with 540"):
        c.send_raw(P.request(8, "vision", images=np.zeros((1, 2, 300, 300, 3), np.uint8)))
    c2 = AuditClient(server.url, TOKEN)
    assert c2.call("info")["protocol"] == P.VERSION
    c2.close()
    logged = [e for e in server.events if e["event"] == "request"]
    assert any(e["error"] == "non_finite" for e in logged) and any(e["ok"] for e in logged)
    assert all({"client", "method", "bytes", "ms", "ok"} <= set(e) for e in logged)


def test_rate_limit_and_timeout_are_error_replies():
    import time

    from guardvla.audit.client import AuditClient, RemoteError
    from guardvla.audit.server import AuditServer, AuditService, ServerConfig
    from guardvla.audit.suspect import LocalSuspect
    from guardvla.models import from_pretrained

    cfg = ServerConfig(port=0, rate=0.5, burst=2, request_timeout_s=0.3)
    service = AuditService(LocalSuspect(from_pretrained(_task_checkpoint())), cfg)
    slow = service.call
    service.call = lambda m, a, cancel=None: (time.sleep(1.0) if m == "vision" else None) or slow(m, a, cancel)
    srv = AuditServer(service, {TOKEN: "t"}, cfg, log_event=lambda e: None).start()
    try:
        c = AuditClient(srv.url, TOKEN)
        with pytest.raises(RemoteError, match="timeout: request took longer than 0.3 s"):
            c.call("vision", images=_obs(1)[0])
        assert c.call("info")["protocol"] == P.VERSION  # info never waits for the model thread
        with pytest.raises(RemoteError, match="rate_limited"):
            c.call("info")
        c.close()
    finally:
        srv.stop()


def test_timed_out_work_is_cancelled_and_the_queue_is_bounded():
    import threading
    import time

    from guardvla.audit.client import AuditClient, RemoteError
    from guardvla.audit.server import AuditServer, AuditService, ServerConfig
    from guardvla.audit.suspect import LocalSuspect
    from guardvla.models import from_pretrained

    cfg = ServerConfig(port=0, request_timeout_s=0.3, work_chunk=1, max_pending=1)
    service = AuditService(LocalSuspect(from_pretrained(_task_checkpoint())), cfg)
    calls = []
    real = service.suspect.vision
    service.suspect.vision = lambda images: (calls.append(len(images)), time.sleep(0.2))[0] or real(images)
    srv = AuditServer(service, {TOKEN: "t"}, cfg, log_event=lambda e: None).start()
    try:
        c = AuditClient(srv.url, TOKEN)
        with pytest.raises(RemoteError, match="timeout"):
            c.call("vision", images=_obs(10)[0])  # ten sub-batches of 0.2 s: times out after the second
        time.sleep(0.5)
        assert len(calls) <= 4  # cancelled at its next sub-batch, not run to the tenth
        results = {}

        def slow(name):
            with AuditClient(srv.url, TOKEN) as cc:
                try:
                    results[name] = cc.call("vision", images=_obs(1)[0])["features"].shape[0]
                except RemoteError as e:
                    results[name] = e.code
        ts = [threading.Thread(target=slow, args=(i,)) for i in range(3)]
        [t.start() for t in ts]
        [t.join(30) for t in ts]
        assert "busy" in results.values() and 1 in results.values()  # one runs, the queue holds no more
        assert c.call("info")["protocol"] == P.VERSION  # info does not wait for the model thread
        c.close()
    finally:
        srv.stop()


# --- remote against local verification -------------------------------------------------------------------------
def test_remote_and_local_verification_agree(smoke_demo, smoke_cfg, tmp_path, capsys):
    from guardvla.ledger import Registry
    from guardvla.audit.server import ServerConfig, build_server
    from guardvla.cli.main import main
    from guardvla.guard.key import load_key
    from guardvla.guard.verify import verify

    out = Path(smoke_cfg.output_dir) / smoke_cfg.name
    suspect = out / "models" / "watermarked" / "final"
    key = load_key(out / "key")
    local, s_local = verify(suspect, key, smoke_cfg)
    local = local.to_dict()
    srv = build_server(suspect, {TOKEN: "verifier"}, ServerConfig(port=0), log_event=lambda e: None).start()
    try:
        remote, s_remote = verify(srv.url, key, smoke_cfg, token=TOKEN)
        remote = remote.to_dict()
        assert remote["mode"] == "remote" and local["mode"] == "local"
        assert remote["decision"] == local["decision"] and remote["sr"] == local["sr"]
        assert remote["suspect_views"] == local["suspect_views"] == 2  # the thresholds for what it reads
        assert abs(remote["wic"] - local["wic"]) < 1e-4 and np.allclose(s_remote, s_local, atol=1e-4)

        # the CLI: register the key, verify remotely by the model's name, read the audit log
        db, tok = tmp_path / "registry.db", tmp_path / "token"
        tok.write_text(f"verifier {TOKEN}\n")
        base = ["--preset", "smoke", "--set", f"output_dir={smoke_cfg.output_dir}", "--set",
                f"cache_dir={smoke_cfg.cache_dir}"]
        assert main(["registry", "add", "quick-wm", "--key", str(out / "key"), "--checkpoint", str(suspect),
                     "--registry", str(db)]) == 0
        capsys.readouterr()
        assert main(["verify", *base, "--remote", srv.url, "--token-file", str(tok), "--key", "quick-wm",
                     "--registry", str(db), "--out", str(tmp_path / "v")]) == 0
        assert json.loads(capsys.readouterr().out)["mode"] == "remote"
        res = json.loads((tmp_path / "v" / "result.json").read_text())
        assert res["decision"] == local["decision"] and abs(res["wic"] - local["wic"]) < 1e-4
        with Registry(db) as reg:
            log = reg.audits("quick-wm")
            assert len(log) == 1 and log[0]["mode"] == "remote" and log[0]["decision"] == local["decision"]
            assert "p_value" in log[0]  # the exact p-value (None for a keyless key) is in the log
            assert reg.list()[0]["audits"] == 1
        assert main(["verify", *base, "--remote", srv.url, "--key", str(out / "key"), "--registry", str(db)]) == 2
        assert "no audit token" in capsys.readouterr().err
    finally:
        srv.stop()


# --- the registry ------------------------------------------------------------------------------------------------
def _fake_key(folder: Path, tag: str) -> Path:
    folder.mkdir(parents=True)
    (folder / "checksums.json").write_text(json.dumps({"tag": tag}))
    return folder


def test_registry_migrates_an_old_file_and_refuses_a_newer_one(tmp_path):
    from guardvla.ledger import SCHEMA_VERSION, Registry

    db = tmp_path / "r.db"
    with Registry(db, upto=1) as old:
        assert old.version == 1
        old.db.execute("INSERT INTO audits (at, key_digest, key_path, suspect, decision, sr, wic, record) "
                       "VALUES ('2026-01-01', 'd', 'k', 's', 'COPY', 1.0, 0.9, '{}')")
    with Registry(db) as reg:
        assert reg.version == SCHEMA_VERSION == 3 and reg.verify_log()["ok"]
        row = reg.audits()[0]
        assert row["suspect"] == "s" and row["mode"] == "local" and row["verifier"] == ""
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            reg.db.execute("UPDATE audits SET decision = 'UNWATERMARKED'")
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            reg.db.execute("DELETE FROM audits")
        reg.db.execute("PRAGMA user_version = 99")
    with pytest.raises(GuardVLAError, match="schema version 99, newer"):
        Registry(db)


def test_registry_is_safe_under_concurrent_writers(tmp_path):
    db, key = tmp_path / "r.db", _fake_key(tmp_path / "key", "a")
    code = ("import sys; from guardvla.ledger import Registry; from guardvla.guard.verdict import Verdict\n"
            "r = Registry(sys.argv[1])\n"
            "for i in range(25): r.log_audit(Verdict(suspect=f'{sys.argv[3]}-{i}', decision='COPY', rule='test', "
            "sr=1.0, tau_sr=0.5, mode='local', wic=0.5), sys.argv[2])\n")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(db), str(key), f"w{w}"]) for w in range(4)]
    assert all(p.wait(120) == 0 for p in procs)
    from guardvla.ledger import Registry

    with Registry(db) as reg:
        rows = reg.audits(limit=1000)
    assert len(rows) == 100 and len({r["id"] for r in rows}) == 100
    assert {r["suspect"] for r in rows} == {f"w{w}-{i}" for w in range(4) for i in range(25)}


def test_registry_add_show_and_key_checks(tmp_path, capsys, monkeypatch):
    from guardvla.ledger import Registry
    from guardvla.runconfig.guard import CotrainConfig
    from guardvla.guard.key import OwnershipKey
    from guardvla.models.base import architecture
    from guardvla.guard.trigger import new_trigger_modules
    from guardvla.models import from_pretrained

    model = from_pretrained(_task_checkpoint())
    p_t, h_c = new_trigger_modules(model.vision.out_dim, model.cfg.projector_hidden, model.cfg.hidden_size,
                                   CotrainConfig())
    meta = {"owner_secret": "010101", "carrier": "stego-residual", "carrier_config": {"_type": "StegoResidualConfig"},
            "views": ["image_third"], "cotrain": CotrainConfig().to_dict(), "architecture": architecture(model),
            "cotrain_models": {}, "thresholds": {}}
    uncal = OwnershipKey(meta, p_t, h_c).save(tmp_path / "uncal")
    cal = OwnershipKey(meta | {"thresholds": {"tau_wic": 0.1, "p_min": 0.5, "delta_sr": 0.05, "null_wics": [0.01],
                                              "reference_histogram": [1]}}, p_t, h_c).save(tmp_path / "key")
    with Registry(tmp_path / "r.db") as reg:
        with pytest.raises(GuardVLAError, match="not calibrated"):
            reg.add("m", uncal)
        rec = reg.add("m", cal, _task_checkpoint())
        assert rec["model"]["checkpoint_sha256"] and rec["keys"][0]["thresholds"]["tau_wic"] == 0.1
        assert "reference_histogram" not in rec["keys"][0]["thresholds"]
        with pytest.raises(GuardVLAError, match="already registered"):
            reg.add("m", cal)
        assert reg.key_path("m") == cal.resolve()
        with pytest.raises(GuardVLAError, match="no protected model 'x'.*registered: m"):
            reg.show("x")

    # the CLI over the same file: list, show, the audit log and one record
    from guardvla.cli.main import main

    db = ["--registry", str(tmp_path / "r.db")]
    with Registry(tmp_path / "r.db") as reg:
        v = Verdict(suspect="s1", decision=COPY, rule="test", sr=0.9, tau_sr=0.5, mode="local", wic=0.8)
        aid = reg.log_audit(v, cal, tmp_path / "rep.md")["audit_id"]
        with pytest.raises(GuardVLAError, match="records a Verdict"):
            reg.log_audit(v.to_dict(), cal)
    capsys.readouterr()
    assert main(["registry", "list", *db]) == 0 and json.loads(capsys.readouterr().out)[0]["audits"] == 1
    assert main(["registry", "show", "m", *db]) == 0
    assert json.loads(capsys.readouterr().out)["audits"][0]["suspect"] == "s1"
    assert main(["audit", "log", "--model", "m", *db]) == 0 and json.loads(capsys.readouterr().out)[0]["id"] == aid
    assert main(["audit", "show", str(aid), *db]) == 0 and json.loads(capsys.readouterr().out)["wic"] == 0.8
    assert main(["registry", "show", "nope", *db]) == 2 and "no protected model 'nope'" in capsys.readouterr().err
    (tmp_path / "out").mkdir()  # --output-dir: the registry verify --set output_dir=DIR logs to
    (tmp_path / "r.db").rename(tmp_path / "out" / "registry.db")
    monkeypatch.delenv("GUARDVLA_REGISTRY", raising=False)
    assert main(["audit", "show", str(aid), "--output-dir", str(tmp_path / "out")]) == 0
    assert json.loads(capsys.readouterr().out)["wic"] == 0.8
    (tmp_path / "out" / "registry.db").rename(tmp_path / "r.db")

    (cal / "checksums.json").write_text((cal / "checksums.json").read_text() + " ")
    with Registry(tmp_path / "r.db") as reg, pytest.raises(GuardVLAError, match="missing or was changed"):
        reg.key_path("m")


def test_serve_cli_starts_authenticates_and_logs(tmp_path):
    import time

    from guardvla.audit.client import AuditClient

    tok, log = tmp_path / "tokens", tmp_path / "log.jsonl"
    tok.write_text(f"# who may audit\nalice {TOKEN}\n")
    proc = subprocess.Popen([sys.executable, "-m", "guardvla.cli.main", "serve", "--model", str(_task_checkpoint()),
                             "--port", "0", "--token-file", str(tok), "--log", str(log)], stderr=subprocess.PIPE)
    try:
        port, t0 = None, time.time()
        while port is None and time.time() - t0 < 120 and proc.poll() is None:
            time.sleep(0.2)
            events = [json.loads(x) for x in log.read_text().splitlines()] if log.is_file() else []
            port = next((e["port"] for e in events if e["event"] == "listening"), None)
        assert port, proc.stderr.read() if proc.poll() is not None else "no listening event"
        with AuditClient(f"ws://127.0.0.1:{port}", TOKEN) as c:
            assert c.call("info")["visual_tokens"]
        events = [json.loads(x) for x in log.read_text().splitlines()]
        assert any(e["event"] == "request" and e["client"] == "alice" and e["method"] == "info" for e in events)
    finally:
        proc.terminate()
        proc.wait(30)
    bad = subprocess.run([sys.executable, "-m", "guardvla.cli.main", "serve", "--model", str(tmp_path)],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "no GuardVLA checkpoint" in bad.stderr
    tok.write_text("alice short\n")
    bad = subprocess.run([sys.executable, "-m", "guardvla.cli.main", "serve", "--model", str(_task_checkpoint()),
                          "--token-file", str(tok)], capture_output=True, text=True)
    assert bad.returncode == 2 and "at least 16 characters" in bad.stderr
