"""openpi's wire format (audit/openpi.py): an unmodified openpi-client gets actions from ``guardvla serve
--protocol openpi``, verification audits such a server with every module call, and a server that offers only
openpi's infer gets the success-rate gate and an INCONCLUSIVE decision that says why."""

from __future__ import annotations

import asyncio
import json
import threading
from pathlib import Path

import numpy as np
import pytest

openpi_client = pytest.importorskip("openpi_client")
from openpi_client import msgpack_numpy  # noqa: E402
from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402

from guardvla.audit import openpi as O  # noqa: E402
from guardvla.audit import protocol as P  # noqa: E402

TOKEN = "openpi-token-0123456789"


def _task_checkpoint() -> Path:
    import guardvla.models

    return next((Path(guardvla.models.__file__).parents[1] / "assets" / "task").glob("*/final"))


def _observation(seed: int = 0, side: int = 96, state_dim: int = 4) -> dict:
    g = np.random.default_rng(seed)
    return {O.IMAGE: g.integers(0, 256, (side, side, 3), dtype=np.uint8),
            O.WRIST: g.integers(0, 256, (side, side, 3), dtype=np.uint8),
            O.STATE: g.normal(size=state_dim).astype(np.float32), O.PROMPT: "close the drawer"}


def _serve(checkpoint: Path, **options):
    from guardvla.audit.server import ServerConfig, build_server

    return build_server(checkpoint, {TOKEN: "openpi-user"}, ServerConfig(port=0, protocol="openpi", **options),
                        log_event=lambda e: None).start()


def test_openpi_framing_round_trips_and_is_checked():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    got = O.unpack(msgpack_numpy.packb({"x": a, "n": np.int64(3), "s": "hi"}))  # openpi's own packer
    np.testing.assert_array_equal(got["x"], a)
    assert got["n"] == 3 and got["s"] == "hi"
    back = msgpack_numpy.unpackb(O.pack({"x": a}))  # and openpi's own unpacker reads ours
    np.testing.assert_array_equal(back["x"], a)
    bad = msgpack_numpy.packb({"x": np.array([np.nan], np.float32)})
    with pytest.raises(P.ProtocolError, match="NaN"):
        O.unpack(bad)
    with pytest.raises(P.ProtocolError, match="not one of"):
        O.unpack(msgpack_numpy.packb({"x": np.zeros(2, np.int8)}))
    with pytest.raises(P.ProtocolError, match="lacks observation/wrist_image"):
        O.observation_args({O.IMAGE: np.zeros((4, 4, 3), np.uint8), O.STATE: np.zeros(4), O.PROMPT: "x"})


def test_an_unmodified_openpi_client_gets_the_models_actions():
    from guardvla.audit.client import RemoteSuspect
    from guardvla.audit.suspect import LocalSuspect
    from guardvla.models import from_pretrained

    model = LocalSuspect(from_pretrained(_task_checkpoint()))
    srv = _serve(_task_checkpoint())
    try:
        policy = WebsocketClientPolicy(host="127.0.0.1", port=srv.port, api_key=TOKEN)
        meta = policy.get_server_metadata()
        assert meta["architecture"]["family"] == model.model.family and "vision" in meta[O.METHODS_FIELD]
        obs = _observation()
        out = policy.infer(obs)
        want = model.act(np.stack([obs[O.IMAGE], obs[O.WRIST]])[None], obs[O.STATE][None], [obs[O.PROMPT]])[0]
        assert out["actions"].shape == want.shape and np.allclose(out["actions"], want, atol=1e-6)
        libero = _observation(1, state_dim=8)  # LIBERO's 8-D state becomes the 4-D proprio
        s = libero[O.STATE]
        want8 = model.act(np.stack([libero[O.IMAGE], libero[O.WRIST]])[None],
                          np.r_[s[:3], s[6] - s[7]][None].astype(np.float32), [libero[O.PROMPT]])[0]
        assert np.allclose(policy.infer(libero)["actions"], want8, atol=1e-6)
        with pytest.raises(RuntimeError, match="observation/state"):  # an error is a text frame, as openpi's
            policy.infer({**obs, O.STATE: np.zeros(5, np.float32)})
        assert np.allclose(policy.infer(obs)["actions"], want, atol=1e-6)  # and the server keeps serving
        images = np.stack([np.stack([obs[O.IMAGE], obs[O.WRIST]])] * 3)
        with RemoteSuspect(srv.url.replace("ws://", O.SCHEME + "ws://"), TOKEN) as rs:  # every module call
            assert np.allclose(rs.vision(images).numpy(), model.vision(images).numpy(), atol=1e-6)
    finally:
        srv.stop()


def _infer_only_server(checkpoint: Path):
    """A server of openpi's kind, written with openpi-client's own framing: metadata, then infer, nothing else."""
    from websockets.asyncio.server import serve

    from guardvla.audit.suspect import LocalSuspect
    from guardvla.models import from_pretrained

    model, ready, box = LocalSuspect(from_pretrained(checkpoint)), threading.Event(), {}

    async def handle(ws):
        await ws.send(msgpack_numpy.packb({"policy": "pi-style"}))
        async for frame in ws:
            obs = msgpack_numpy.unpackb(frame)
            images = np.stack([obs[O.IMAGE], obs[O.WRIST]])[None]
            act = model.act(images, np.asarray(obs[O.STATE], np.float32)[None], [obs[O.PROMPT]])[0]
            await ws.send(msgpack_numpy.packb({"actions": act}))

    async def main():
        async with serve(handle, "127.0.0.1", 0, compression=None, max_size=None) as server:
            box["port"], box["loop"], box["stop"] = server.sockets[0].getsockname()[1], asyncio.get_running_loop(), \
                asyncio.Event()
            ready.set()
            await box["stop"].wait()

    thread = threading.Thread(target=lambda: asyncio.run(main()), daemon=True)
    thread.start()
    ready.wait(30)
    return box, thread


def test_verify_audits_an_openpi_server_and_says_what_infer_alone_allows(smoke_demo, smoke_cfg, tmp_path, capsys):
    from guardvla.cli.main import main
    from guardvla.guard.key import load_key
    from guardvla.guard.verify import verify

    out = Path(smoke_cfg.output_dir) / smoke_cfg.name
    suspect = out / "models" / "watermarked" / "final"
    key = load_key(out / "key")
    local, _ = verify(suspect, key, smoke_cfg)
    local = local.to_dict()
    srv = _serve(suspect)
    try:
        remote, _ = verify(srv.url.replace("ws://", O.SCHEME + "ws://"), key, smoke_cfg, token=TOKEN)
        remote = remote.to_dict()
        assert remote["decision"] == local["decision"] and remote["sr"] == local["sr"]
        assert abs(remote["wic"] - local["wic"]) < 1e-4 and remote["p_value"] == local["p_value"]  # None: no exact
        # test on the smoke key; the exact test through openpi's framing: tests/test_evidence.py's remote case
        tok = tmp_path / "token"
        tok.write_text(f"verifier {TOKEN}\n")
        base = ["--preset", "smoke", "--set", f"output_dir={smoke_cfg.output_dir}", "--set",
                f"cache_dir={smoke_cfg.cache_dir}", "--no-progress"]
        assert main(["verify", *base, "--remote", srv.url, "--protocol", "openpi", "--token-file", str(tok),
                     "--key", str(out / "key"), "--no-log", "--out", str(tmp_path / "v")]) == 0
        assert json.loads((tmp_path / "v" / "result.json").read_text())["decision"] == local["decision"]
    finally:
        srv.stop()
    box, thread = _infer_only_server(suspect)
    try:
        url = f"ws://127.0.0.1:{box['port']}"
        assert main(["verify", *base, "--remote", url, "--protocol", "openpi", "--token-file", str(tok),
                     "--key", str(out / "key"), "--no-log", "--out", str(tmp_path / "infer")]) == 0
        rec = json.loads((tmp_path / "infer" / "result.json").read_text())
        assert rec["mode"] == "remote-infer" and rec["p_value"] is None and rec["wic"] is None
        assert rec["sr"] == local["sr"]  # the same rollouts, through infer one observation at a time
        assert rec["decision"] == ("CRASHED" if local["decision"] == "CRASHED" else "INCONCLUSIVE")
        report = (tmp_path / "infer" / "report.md").read_text()
        assert "no ownership claim can be made through this access" in report
    finally:
        box["loop"].call_soon_threadsafe(box["stop"].set)
        thread.join(10)


def test_guardvla_serve_protocol_openpi_answers_openpi_client(tmp_path):
    """The command line itself (`guardvla serve --protocol openpi`, a subprocess) and openpi-client's policy."""
    from guardvla.experiments.audit_load import _start_server

    tok, log = tmp_path / "tokens", tmp_path / "log.jsonl"
    tok.write_text(f"openpi-user {TOKEN}\n")
    proc, port = _start_server(_task_checkpoint(), tok, log, protocol="openpi")
    try:
        policy = WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=TOKEN)
        actions = policy.infer(_observation())["actions"]
        assert actions.dtype == np.float32 and actions.shape[1] == 7 and np.isfinite(actions).all()
        with pytest.raises(Exception):  # no key: refused before the websocket opens (HTTP 401)
            WebsocketClientPolicy(host="127.0.0.1", port=port, api_key="wrong-token-0123456789")
    finally:
        proc.terminate()
        proc.wait(30)
    events = [json.loads(x) for x in log.read_text().splitlines()]
    assert any(e["event"] == "request" and e["method"] == "infer" and e["ok"] for e in events)


def test_openpi_errors_reach_openpi_client_as_text_and_calls_stay_framed():
    """A frame that fails to decode (a dtype outside the allowed ones, a NaN state) is a text error, which
    openpi-client raises; a named call that fails is a framed error map; the server keeps serving."""
    from guardvla.audit.client import AuditClient
    from guardvla.config import GuardVLAError

    srv = _serve(_task_checkpoint())
    try:
        policy = WebsocketClientPolicy(host="127.0.0.1", port=srv.port, api_key=TOKEN)
        with pytest.raises(RuntimeError, match="not one of"):
            policy.infer({**_observation(), O.STATE: np.zeros(4, np.int16)})
        with pytest.raises(RuntimeError, match="NaN"):
            policy.infer({**_observation(), O.STATE: np.full(4, np.nan, np.float32)})
        with AuditClient(O.SCHEME + srv.url, TOKEN) as c:
            rep = c.send_raw(O.pack({O.METHOD: "weights", O.ID: 5}))
            assert rep[O.ID] == 5 and not rep["ok"] and rep["error"]["code"] == "unknown_method"
            with pytest.raises(GuardVLAError, match="does not offer the call 'weights'"):
                c.call("weights")
            assert c.call("info")["visual_tokens"]
        assert policy.infer(_observation())["actions"].shape[1] == 7
    finally:
        srv.stop()
