"""The fuzz study: bad inputs at every boundary where files or peers reach GuardVLA, each with what must happen.

A case feeds one bad (or, as a control, one good) input to the entry point that reads it and records what
happened, against what was expected:

- ``checkpoint``: mutated checkpoint folders through ``guardvla.models.from_pretrained`` (what every command loads
  a checkpoint with): missing, empty, truncated, random or non-UTF-8 files; configs of the wrong shape; weights of
  the wrong shape, dtype or name; NaN weights; a broken tokenizer.
- ``dataset``: mutated episode datasets through ``ChunkDataset`` (what training reads): meta, stats and episodes
  broken the same ways, fields missing, wrong dtypes and shapes, NaN actions, pickled arrays.
- ``key``: mutated ownership keys through ``load_key(require_signed=True)`` (what ``verify`` and ``registry add``
  call) and ``guardvla key verify``: files missing or spoiled, checksums recomputed after an edit, signatures
  dropped or forged, thresholds and evidence fields out of range (also when the owner re-signed them).
- ``config``: bad ``--set`` overrides and config files through ``apply_overrides`` and ``Config.load``.
- ``token``: bad token files through ``read_tokens`` (the server's) and ``read_token_file`` (the client's).
- ``registry``: broken registry files through ``Registry``.
- ``frame``: malformed requests sent to a live audit server (random bytes, truncations, every argument of the
  wrong type, dtype, rank, size or value, overflowing floats, long strings), and bad handshakes; the server must
  answer each with a named error reply and keep serving.
- ``hostile``: ``guardvla verify --remote`` against every mode of guardvla.audit.hostile.HostileServer.
- ``lost``: what a refused or repeated command must leave intact (an earlier verification's report, a registry).
- ``tamper``: an audit log edited through a plain SQLite connection (``LOG_ATTACKS``: REPLACE, DELETE, dropped or
  altered triggers, reordered rows, a rehashed chain, a forged row, a cut tail against a receipt) must be reported
  by ``guardvla audit verify`` (exit 1).

Observed outcomes: ``refused`` (a one-line GuardVLAError or ConfigError; exit code 2 on the command line),
``accepted``, ``error-reply`` (the server answered with a named error), ``closed`` (the websocket layer refused a
frame over the size limit), ``failed-trials`` (verification ran, the trials with invalid actions counted as
failures), ``detected`` (audit verify reported the tampering), ``traceback`` (anything else escaped), ``server-error`` (an ``internal`` reply, an HTTP 500 or a dead
server). Totals: ``tracebacks``, ``accepted_bad`` (expected a refusal, got an acceptance), ``server_errors``,
``lost``.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from guardvla import constants as K
from guardvla.audit import protocol as P
from guardvla.audit.client import AuditClient
from guardvla.audit.hostile import MODES, HostileServer
from guardvla.audit.server import AuditService, ServerConfig, build_server, read_tokens
from guardvla.audit.suspect import LocalSuspect
from guardvla.cli.audit import read_token_file
from guardvla.cli.main import main
from guardvla.config import ConfigError, GuardVLAError, apply_overrides
from guardvla.runconfig import RunConfig
from guardvla.runconfig.guard import CotrainConfig
from guardvla.data import format as F
from guardvla.data.loader import ChunkDataset
from guardvla.guard.key import FILES, SIGNATURE, OwnershipKey, load_key, sign_key
from guardvla.guard.trigger import new_trigger_modules
from guardvla.guard.verdict import COPY, CRASHED, Verdict
from guardvla.io import atomic_write_json, sha256_file
from guardvla.ledger import CHAIN_FIELDS, GENESIS, TRIGGERS, Registry, row_hash
from guardvla.models import from_pretrained
from guardvla.models.base import architecture
from guardvla.precision import machine_record
from guardvla.run.pipeline import shipped_task_checkpoint
from guardvla.run.presets import get_preset
from guardvla.signing import Identity


KINDS = ("checkpoint", "dataset", "key", "config", "token", "registry", "frame", "hostile", "lost", "tamper")
REFUSED, ACCEPTED, ERROR_REPLY, CLOSED, FAILED_TRIALS = "refused", "accepted", "error-reply", "closed", "failed-trials"
DETECTED = "detected"
TRACEBACK, SERVER_ERROR = "traceback", "server-error"
TOKEN = "fuzz-token-0123456789abcdef"


@dataclass(frozen=True)
class Case:
    kind: str
    input: str
    expected: str
    run: Callable[[], tuple[str, str]]
    """Runs the case: (observed outcome, message)."""


def task_checkpoint() -> Path:
    return shipped_task_checkpoint()


def _one_line(fn: Callable[[], Any]) -> tuple[str, str]:
    """refused (a GuardVLA or config error on one line), accepted, or traceback."""
    try:
        fn()
    except (GuardVLAError, ConfigError) as e:
        msg = str(e)
        return (REFUSED if "\n" not in msg and msg else TRACEBACK), msg[:300]
    except Exception as e:  # noqa: BLE001 - what the study counts
        return TRACEBACK, f"{type(e).__name__}: {str(e)[:240]}"
    return ACCEPTED, ""


def cli(argv: list[str]) -> tuple[int, str, str]:
    """``guardvla ARGV`` in-process: (exit code, stdout, stderr); an escaping exception is exit code -1."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 2
        except Exception as e:  # noqa: BLE001
            return -1, out.getvalue(), f"{type(e).__name__}: {e}"
    return rc, out.getvalue(), err.getvalue()


def _cli_outcome(argv: list[str]) -> tuple[str, str]:
    rc, out, err = cli(argv)
    err = err.strip()
    if rc == 2 and err and "\n" not in err.strip().splitlines()[-1] and "Traceback" not in err:
        return REFUSED, err.splitlines()[-1][:300]
    if rc == 0:
        return ACCEPTED, out[-300:]
    return TRACEBACK, (err or out)[-300:]


# --- byte-level spoilers ----------------------------------------------------------------------------------------
def spoilers(data: bytes, rng: np.random.Generator, n_cut: int, n_random: int) -> list[tuple[str, bytes]]:
    """Ways to break a file's bytes: empty, truncations, random bytes, non-UTF-8, a flipped header."""
    out = [("empty", b""), ("non-UTF-8 bytes", b"\xff\xfe\xfa" * 20)]
    for f in np.linspace(0.02, 0.98, n_cut):
        out.append((f"truncated at {f:.0%}", data[: max(1, int(len(data) * f))]))
    for i in range(n_random):
        out.append((f"random bytes #{i}", rng.integers(0, 256, int(rng.integers(1, 4096)), dtype=np.uint8).tobytes()))
    return out


# --- checkpoints --------------------------------------------------------------------------------------------
def _ckpt_copy(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes()) if f.stat().st_size < 2**20 else os.link(f, dst / f.name)
    return dst


def checkpoint_cases(work: Path, rng: np.random.Generator) -> list[Case]:
    from safetensors.torch import load_file, save_file

    src = task_checkpoint()
    cfg = json.loads((src / "config.json").read_text())
    sd = load_file(str(src / "model.safetensors"))
    name0 = next(iter(sd))
    cases, n = [], [0]

    def folder(what: str, write: Callable[[Path], None], expected: str = REFUSED) -> None:
        n[0] += 1
        d = work / f"ckpt-{n[0]:03d}"

        def run() -> tuple[str, str]:
            if not d.exists():
                _ckpt_copy(src, d)
                write(d)
            return _one_line(lambda: from_pretrained(d))
        cases.append(Case("checkpoint", what, expected, run))

    def put(name: str, data: bytes):
        def w(d: Path):
            (d / name).unlink(missing_ok=True)
            (d / name).write_bytes(data)
        return w

    def cfg_with(change: Callable[[dict], Any]):
        def w(d: Path):
            c = json.loads(json.dumps(cfg))
            c = change(c) or c
            (d / "config.json").unlink()
            (d / "config.json").write_text(json.dumps(c))
        return w

    def weights(change: Callable[[dict], dict]):
        def w(d: Path):
            (d / "model.safetensors").unlink()
            save_file(change(dict(sd)), str(d / "model.safetensors"))
        return w

    folder("the shipped task model, untouched (control)", lambda d: None, ACCEPTED)
    for f in ("config.json", "model.safetensors"):
        folder(f"{f} missing", lambda d, f=f: (d / f).unlink())
    raw_cfg, raw_w = (src / "config.json").read_bytes(), (src / "model.safetensors").read_bytes()
    for what, data in spoilers(raw_cfg, rng, 6, 4):
        folder(f"config.json: {what}", put("config.json", data))
    for what, data in spoilers(raw_w, rng, 10, 6):
        folder(f"model.safetensors: {what}", put("model.safetensors", data))
    folder("model.safetensors: header length of 2^60", put("model.safetensors", (2**60).to_bytes(8, "little") + b"{}"))
    folder("model.safetensors: header not JSON", put("model.safetensors", (8).to_bytes(8, "little") + b"notjson!"))
    for what, data in [("a list", b"[1, 2]"), ("null", b"null"), ("a number", b"7")]:
        folder(f"config.json: {what}", put("config.json", data))
    for what, change in [("no family", lambda c: c.pop("family")), ("family unknown", lambda c: c.update(family="x")),
                         ("family a number", lambda c: c.update(family=3)), ("model a list", lambda c: c.update(model=[])),
                         ("model with an unknown field", lambda c: c["model"].update(bogus=1)),
                         ("hidden_size -1", lambda c: c["model"].update(hidden_size=-1)),
                         ("hidden_size 0", lambda c: c["model"].update(hidden_size=0)),
                         ("hidden_size a string", lambda c: c["model"].update(hidden_size="big")),
                         ("hidden_size doubled", lambda c: c["model"].update(hidden_size=2 * c["model"]["hidden_size"])),
                         ("image_size 7", lambda c: c["model"].update(image_size=7)),
                         ("normalizer a string", lambda c: c.update(normalizer="x")),
                         ("normalizer with NaN", lambda c: c["normalizer"].update(action_low=[math.nan] * 7)),
                         ("normalizer of the wrong width", lambda c: c["normalizer"].update(proprio_mean=[0.0] * 3)),
                         ("normalizer without proprio_std", lambda c: c["normalizer"].pop("proprio_std"))]:
        folder(f"config.json: {what}", cfg_with(change))
    folder("tokenizer.json missing", lambda d: (d / "tokenizer.json").unlink())
    for what, data in [("garbage", b"\x00\x01garbage"), ("an empty map", b"{}"), ("a list", b"[]")]:
        folder(f"tokenizer.json: {what}", put("tokenizer.json", data))
    t0 = sd[name0]
    for what, change in [
        ("a tensor of another shape", lambda s: {**s, name0: t0.reshape(-1)[: max(1, t0.numel() // 2)].clone()}),
        ("a tensor missing", lambda s: {k: v for k, v in s.items() if k != name0}),
        ("an extra tensor", lambda s: {**s, "bogus.weight": t0.clone()}),
        ("a float tensor stored as int8", lambda s: {**s, name0: t0.to(dtype=__import__("torch").int8)}),
        ("NaN weights", lambda s: {**s, name0: t0.clone().fill_(math.nan)}),
        ("infinite weights", lambda s: {**s, name0: t0.clone().fill_(math.inf)}),
        ("no tensors at all", lambda s: {})]:
        folder(f"model.safetensors: {what}", weights(change))
    return cases


# --- datasets ---------------------------------------------------------------------------------------------------
def _write_dataset(root: Path, episodes: int = 2, steps: int = 6, size: int = 32) -> None:
    rng = np.random.default_rng(0)
    for i in range(episodes):
        F.write_episode(F.episode_path(root, "drawer-close", i), {
            K.THIRD_PERSON: rng.integers(0, 255, (steps, size, size, 3), dtype=np.uint8),
            K.WRIST: rng.integers(0, 255, (steps, size, size, 3), dtype=np.uint8),
            K.PROPRIO: rng.normal(size=(steps, K.PROPRIO_DIM)).astype(np.float32),
            K.ACTION: rng.uniform(-1, 1, (steps, K.ACTION_DIM)).astype(np.float32),
            K.TASK_ID: 0, "init_index": i, K.INSTRUCTION: "close the drawer"})
    F.save_meta(root, F.DatasetMeta("metaworld", 80, size, ("drawer-close",), ("close the drawer",)))
    F.compute_stats(root)  # writes stats.json


def dataset_cases(work: Path, rng: np.random.Generator) -> list[Case]:
    good = work / "dataset-good"
    if not good.exists():
        _write_dataset(good)
    ep0 = Path("episodes/drawer-close/ep_00000.npz")
    cases, n = [], [0]

    def dataset(what: str, spoil: Callable[[Path], None], expected: str = REFUSED) -> None:
        n[0] += 1
        d = work / f"data-{n[0]:03d}"

        def run() -> tuple[str, str]:
            if not d.exists():
                shutil.copytree(good, d)
                spoil(d)
            return _one_line(lambda: ChunkDataset(d, chunk_size=4))
        cases.append(Case("dataset", what, expected, run))

    def put(rel, data: bytes):
        return lambda d: (d / rel).write_bytes(data)

    def episode(change: Callable[[dict], dict | None]):
        def w(d: Path):
            with np.load(good / ep0) as z:
                ep = {k: z[k] for k in z.files}
            ep = change(ep) or ep
            with open(d / ep0, "wb") as f:
                np.savez(f, **ep)
        return w

    dataset("a dataset written by the format's own writer (control)", lambda d: None, ACCEPTED)
    for rel in ("meta.json", "stats.json"):
        dataset(f"{rel} missing", lambda d, rel=rel: (d / rel).unlink())
        for what, data in spoilers((good / rel).read_bytes(), rng, 4, 2):
            dataset(f"{rel}: {what}", put(rel, data))
    for what, meta in [("a list", []), ("version 99", "version"), ("no tasks", "tasks"),
                       ("tasks a string", "tasks-str"), ("image_size a string", "size")]:
        def spoil_meta(d, meta=meta):
            m = json.loads((good / "meta.json").read_text())
            if meta == []:
                m = []
            elif meta == "version":
                m["version"] = 99
            elif meta == "tasks":
                m.pop("tasks")
            elif meta == "tasks-str":
                m["tasks"] = "drawer-close"
            else:
                m["image_size"] = "big"
            (d / "meta.json").write_text(json.dumps(m))
        dataset(f"meta.json: {what}", spoil_meta)
    for what, st in [("NaN in the action mean", ("action", "mean", [math.nan] * 7)),
                     ("a 3-wide action std", ("action", "std", [1.0] * 3)),
                     ("proprio stats missing", ("proprio", None, None))]:
        def spoil_stats(d, st=st):
            s = json.loads((good / "stats.json").read_text())
            if st[1] is None:
                s.pop(st[0])
            else:
                s[st[0]][st[1]] = st[2]
            (d / "stats.json").write_text(json.dumps(s))
        dataset(f"stats.json: {what}", spoil_stats)
    for what, data in spoilers((good / ep0).read_bytes(), rng, 6, 3):
        dataset(f"episode: {what}", put(ep0, data))
    for field in (*K.IMAGE_KEYS, K.PROPRIO, K.ACTION, K.TASK_ID, "init_index", K.INSTRUCTION):
        dataset(f"episode: {field} missing", episode(lambda ep, f=field: {k: v for k, v in ep.items() if k != f}))
    for what, change in [
        ("actions 3-D", lambda ep: ep.update({K.ACTION: ep[K.ACTION][:, :3]})),
        ("proprio 9-D", lambda ep: ep.update({K.PROPRIO: np.zeros((len(ep[K.PROPRIO]), 9), np.float32)})),
        ("images as float", lambda ep: ep.update({K.THIRD_PERSON: ep[K.THIRD_PERSON].astype(np.float32)})),
        ("images without a colour axis", lambda ep: ep.update({K.WRIST: ep[K.WRIST][..., 0]})),
        ("one step fewer of proprio", lambda ep: ep.update({K.PROPRIO: ep[K.PROPRIO][:-1]})),
        ("one image fewer", lambda ep: ep.update({K.THIRD_PERSON: ep[K.THIRD_PERSON][:-1]})),
        ("a NaN action", lambda ep: ep[K.ACTION].__setitem__((0, 0), np.nan)),
        ("an infinite proprio value", lambda ep: ep[K.PROPRIO].__setitem__((1, 2), np.inf)),
        ("actions as float64", lambda ep: ep.update({K.ACTION: ep[K.ACTION].astype(np.float64)})),
        ("zero steps", lambda ep: ep.update({k: v[:0] for k, v in ep.items() if getattr(v, "ndim", 0) > 0})),
        ("an object (pickled) instruction", lambda ep: ep.update({K.INSTRUCTION: np.array([{"x": 1}], dtype=object)})),
        ("a task id that is text", lambda ep: ep.update({K.TASK_ID: np.array("zero")}))]:
        dataset(f"episode: {what}", episode(change))
    dataset("no episodes", lambda d: shutil.rmtree(d / "episodes"))
    return cases


# --- keys -----------------------------------------------------------------------------------------------------
def owner_key(folder: Path) -> Path:
    """A calibrated key signed by this machine's identity on the shipped task model's interface (random trigger
    modules): the good key every key case spoils, and the key of the hostile-server cases."""
    if (folder / "checksums.json").is_file():
        return folder
    model = from_pretrained(task_checkpoint())
    import torch

    torch.manual_seed(0)
    p_t, h_c = new_trigger_modules(model.vision.out_dim, model.cfg.projector_hidden, model.cfg.hidden_size,
                                   CotrainConfig())
    th = {"rule": "null", "sr_floor": "relative", "p_min": 0.5, "kappa": 0.5, "clean_reference_sr": 1.0,
          "delta_sr": 0.05, "calibration_n": 16, "tau_wic": 0.5, "tau_wic_quantile": 0.1, "wic_floor": 0.5,
          "n0": 100, "delta_wic": 0.01, "dkw_epsilon": 0.1, "false_claim_bound": 0.11, "beta": 0.05,
          "per_query_fpr": 0.0, "null_models": ["n1"], "null_wics": [0.01], "null_wic_by_model": {"n1": 0.01},
          "warnings": [], "reference_histogram": [1] * 20, "views": 2}
    meta = {"owner_secret": "110100", "carrier": "stego-residual", "carrier_config": {"_type": "StegoResidualConfig"},
            "views": list(K.IMAGE_KEYS), "cotrain": CotrainConfig().to_dict(), "architecture": architecture(model),
            "cotrain_models": {}, "thresholds": th}
    OwnershipKey(meta, p_t, h_c).save(folder)
    return folder


def key_cases(work: Path, rng: np.random.Generator) -> list[Case]:
    good = owner_key(work / "key-good")
    cases, n = [], [0]

    def key(what: str, spoil: Callable[[Path], None], expected: str = REFUSED) -> None:
        n[0] += 1
        d = work / f"key-{n[0]:03d}"

        def run() -> tuple[str, str]:
            if not d.exists():
                shutil.copytree(good, d)
                spoil(d)
            lib = _one_line(lambda: load_key(d, require_signed=True))
            rc, out, err = cli(["key", "verify", str(d)])
            if lib[0] == TRACEBACK or rc not in (0, 1):
                return TRACEBACK, lib[1] or err[-200:]
            if (rc == 1) != (lib[0] == REFUSED):
                return TRACEBACK, f"load_key {lib[0]}, key verify exit {rc}"
            return lib
        cases.append(Case("key", what, expected, run))

    def resum(d: Path) -> None:
        (d / "checksums.json").write_text(json.dumps({f: sha256_file(d / f) for f in FILES}))

    def meta_edit(change: Callable[[dict], Any], resign: bool):
        def w(d: Path):
            m = json.loads((d / "key.json").read_text())
            m = change(m) or m
            (d / "key.json").write_text(json.dumps(m))
            resum(d)
            if resign:
                sign_key(d)
        return w

    key("the owner's key, untouched (control)", lambda d: None, ACCEPTED)
    for f in (*FILES, "checksums.json", SIGNATURE):
        key(f"{f} missing", lambda d, f=f: (d / f).unlink())
        for what, data in spoilers((good / f).read_bytes(), rng, 2, 1):
            key(f"{f}: {what}", lambda d, f=f, data=data: (d / f).write_bytes(data))
    key("checksums.json: a list", lambda d: (d / "checksums.json").write_text("[]"))
    key("signature.json: another algorithm", lambda d: (d / SIGNATURE).write_text(json.dumps(
        {**json.loads((good / SIGNATURE).read_text()), "algorithm": "rsa"})))
    key("signature.json: another owner's public key", lambda d: (d / SIGNATURE).write_text(json.dumps(
        {**json.loads((good / SIGNATURE).read_text()), "public_key": Identity.generate().public_hex})))
    key("the projector of another key, checksums recomputed", lambda d: (
        __import__("safetensors.torch", fromlist=["save_file"]).save_file(
            {k: v + 0.01 for k, v in __import__("safetensors.torch", fromlist=["load_file"]).load_file(
                str(d / "trigger_projector.safetensors")).items()}, str(d / "trigger_projector.safetensors")),
        resum(d)))
    key("tau_wic lowered, checksums recomputed, not re-signed",
        meta_edit(lambda m: m["thresholds"].update(tau_wic=0.01), resign=False))
    key("tau_wic lowered, checksums recomputed, signature dropped",
        lambda d: (meta_edit(lambda m: m["thresholds"].update(tau_wic=0.01), resign=False)(d), (d / SIGNATURE).unlink()))
    bad_values = {"tau_wic": [0.0, -5.0, math.nan, math.inf, 2.0, "0.5", None, True],
                  "delta_sr": [0.0, 1.0, -0.1], "delta_wic": [0.0, 1.5], "p_min": [-1.0, 2.0],
                  "kappa": [math.nan, 3.0], "clean_reference_sr": [1.5, -0.5], "wic_floor": [-1.0, 7.0],
                  "beta": [2.0], "dkw_epsilon": [-1.0, math.nan]}
    for field, values in bad_values.items():
        for v in values:
            key(f"thresholds.{field} = {v!r}, re-signed by the owner",
                meta_edit(lambda m, f=field, v=v: m["thresholds"].update({f: v}), resign=True))
    key("thresholds without tau_wic, re-signed", meta_edit(lambda m: m["thresholds"].pop("tau_wic"), resign=True))
    key("thresholds a list, re-signed", meta_edit(lambda m: m.update(thresholds=[1]), resign=True))
    spec = {"alpha": 1e-6, "hidden": 8, "dim": 128, "frames": 50}
    for what, change in [("alpha 0", {"alpha": 0}), ("alpha 1", {"alpha": 1}), ("alpha NaN", {"alpha": math.nan}),
                         ("alpha a string", {"alpha": "small"}), ("hidden >= dim", {"hidden": 128}),
                         ("frames 0", {"frames": 0}), ("dim a float", {"dim": 12.5})]:
        key(f"evidence.{what}, re-signed", meta_edit(lambda m, c=change: m.update(evidence={**spec, **c}), resign=True))
    key("evidence a string, re-signed", meta_edit(lambda m: m.update(evidence="yes"), resign=True))
    key("key.json: a list, re-signed", meta_edit(lambda m: [m], resign=True))
    key("key.json: another format, re-signed", meta_edit(lambda m: m.update(format="other/9"), resign=True))
    key("key.json: no architecture, re-signed", meta_edit(lambda m: m.pop("architecture"), resign=True))
    key("key.json: cotrain a number, re-signed", meta_edit(lambda m: m.update(cotrain=5), resign=True))
    key("key.json: views a number, re-signed", meta_edit(lambda m: m.update(views=2), resign=True))
    key("key.json: an unknown view, re-signed", meta_edit(lambda m: m.update(views=["image_top"]), resign=True))
    key("key.json: owner_secret a number, re-signed", meta_edit(lambda m: m.update(owner_secret=5), resign=True))
    key("key.json: projector_hidden changed, re-signed",
        meta_edit(lambda m: m["architecture"].update(projector_hidden=m["architecture"]["projector_hidden"] + 1),
                  resign=True))
    return cases


# --- configs and tokens --------------------------------------------------------------------------------------
def config_cases(work: Path) -> list[Case]:
    base = get_preset("smoke")
    cases = [Case("config", "a valid override (control)", ACCEPTED,
                  lambda: _one_line(lambda: apply_overrides(base, ["train.steps=5"])))]
    for o in ["train.steps=abc", "train.steps=-1", "train.steps=0", "train.lr=0", "train.lr=fast", "train.lr=nan",
              "train.batch_size=0", "train.bogus=1", "bogus.steps=1", "train", "=1", "train.steps=1.5",
              "env.tasks=", "env.tasks=not-a-task", "env.backend=gazebo", "env.image_size=-3", "model.family=x",
              "model.hidden_size=0", "guard.verify.alpha=2", "guard.verify.alpha=0", "guard.imprint.key=short",
              "guard.calibrate.rule=vibes", "eval.episodes_per_task=0", "train.lora=maybe", "guard.recipe.lr=-1",
              "model.hidden_size=" + "9" * 400, "name=" + "x" * 10000 + "/..", "name="]:
        cases.append(Case("config", f"--set {o[:80]}", REFUSED, lambda o=o: _one_line(lambda: apply_overrides(base, [o]))))
    for what, text in [("a list", "[1, 2]"), ("garbage", "\x00garbage"), ("an unknown type", '{"_type": "Evil"}'),
                       ("an unknown field", '{"_type": "RunConfig", "bogus": 1}'), ("empty", ""),
                       ("non-UTF-8", None), ("a number", "3")]:
        p = work / f"config-{len(cases):03d}.json"

        def run(p=p, text=text):
            p.write_bytes(b"\xff\xfe" * 8) if text is None else p.write_text(text)
            return _one_line(lambda: RunConfig.load(p))
        cases.append(Case("config", f"config file: {what}", REFUSED, run))
    cases.append(Case("config", "an unknown preset", REFUSED, lambda: _cli_outcome(["presets", "--show", "defualt"])))
    return cases


def token_cases(work: Path) -> list[Case]:
    cases = []
    for what, data, server_ok, client_ok in [
        ("a good token file (control)", f"verifier {TOKEN}\n".encode(), True, True),
        ("empty", b"", False, False), ("comments only", b"# nothing\n", False, False),
        ("a short token", b"verifier abc\n", False, True), ("three fields", f"a b {TOKEN}\n".encode(), False, True),
        ("non-UTF-8", b"\xff\xfe\xfd tok\n", False, False), ("binary zeros", b"\0" * 64, False, True),
        ("missing", None, False, False)]:
        p = work / f"token-{len(cases):03d}"

        def write(p=p, data=data):
            if data is not None:
                p.write_bytes(data)
        cases.append(Case("token", f"server token file: {what}", ACCEPTED if server_ok else REFUSED,
                          lambda p=p, w=write: (w(), _one_line(lambda: read_tokens(p)))[1]))
        cases.append(Case("token", f"client token file: {what}", ACCEPTED if client_ok else REFUSED,
                          lambda p=p, w=write: (w(), _one_line(lambda: read_token_file(str(p))))[1]))
    return cases


def registry_cases(work: Path) -> list[Case]:
    def reg(what: str, write: Callable[[Path], None], expected: str = REFUSED) -> Case:
        p = work / f"registry-{abs(hash(what)) % 10**8}.db"

        def run():
            write(p)
            return _one_line(lambda: Registry(p).close())
        return Case("registry", what, expected, run)

    def newer(p: Path):
        import sqlite3

        c = sqlite3.connect(str(p))
        c.execute("PRAGMA user_version = 99")
        c.close()

    def truncated(p: Path):
        Registry(p).close()
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 3])
    return [reg("a new registry (control)", lambda p: None, ACCEPTED),
            reg("random bytes", lambda p: p.write_bytes(np.random.default_rng(1).bytes(5000))),
            reg("a text file", lambda p: p.write_text("not a database\n" * 100)),
            reg("a newer schema", newer), reg("a folder", lambda p: p.mkdir()), reg("truncated", truncated)]


# --- the audit server -----------------------------------------------------------------------------------------
def frame_sender(server_url: str) -> Callable[[bytes], tuple[str, str]]:
    """send(frame) -> (outcome, message) over one kept connection to a live server (reopened after a close):
    accepted, error-reply, closed (a frame over the size limit) or server-error (an ``internal`` reply)."""
    conn: dict[str, Any] = {}

    def send(data: bytes) -> tuple[str, str]:
        if conn.get("c") is None:
            conn["c"] = AuditClient(server_url, TOKEN, timeout=60)
        try:
            rep = conn["c"].send_raw(data)
        except GuardVLAError as e:
            conn["c"] = None
            return (CLOSED if "1009" in str(e) else SERVER_ERROR), str(e)[:200]
        if rep.get("ok"):
            return ACCEPTED, ""
        err = rep.get("error") or {}
        code = SERVER_ERROR if err.get("code") == "internal" else ERROR_REPLY
        return code, f"{err.get('code')}: {str(err.get('message'))[:200]}"

    return send


def frame_cases(server_url: str, rng: np.random.Generator) -> list[Case]:
    """Bad requests to a live server (its max_batch 16, max_request_bytes 4 MiB)."""
    import msgpack

    sender = frame_sender(server_url)

    def send(data: bytes, expected: str) -> tuple[str, str]:
        return sender(data)

    B, side = 2, 96
    img = rng.integers(0, 255, (B, len(K.IMAGE_KEYS), side, side, 3), dtype=np.uint8)
    pro = rng.normal(size=(B, K.PROPRIO_DIM)).astype(np.float32)
    ins = ["close the drawer"] * B
    good = {"images": img, "proprio": pro, "instructions": ins}
    cases = [Case("frame", "a valid act request (control)", ACCEPTED, lambda: send(P.request(1, "act", **good), ACCEPTED)),
             Case("frame", "a valid info request (control)", ACCEPTED, lambda: send(P.request(2, "info"), ACCEPTED))]

    def frame(what: str, data: bytes | Callable[[], bytes], expected: str = ERROR_REPLY) -> None:
        cases.append(Case("frame", what, expected, lambda: send(data() if callable(data) else data, expected)))

    valid = P.request(3, "act", **good)
    for what, data in spoilers(valid, rng, 30, 20):
        frame(f"act request: {what}", data)
    pool = [None, True, 0, -1, 2**62, 1.5, math.nan, "", "x" * 5000, [], [1, "a"], {}, {"a": [1]}, b"\0" * 100,
            img.astype(np.float32), img[:, :1], pro, pro[:, :1], np.zeros((3, 4), np.float64) + 1e300, ins, ins[:1]]
    for i in range(60):  # random arguments, property-based: each request mixes values from the pool
        method = ["act", "vision", "llm", "act_tokens", "info"][int(rng.integers(0, 5))]
        names = ["images", "proprio", "instructions", "visual_tokens", "extra"]
        args = {n: pool[int(rng.integers(0, len(pool)))] for n in names if rng.random() < 0.7}
        has_nan = any(isinstance(v, float) and math.isnan(v) for v in args.values())
        expected = ACCEPTED if method == "info" and not has_nan else ERROR_REPLY  # a NaN anywhere is refused

        def make(method=method, args=args, i=i):
            return msgpack.packb({"id": 100 + i, "method": method, "args": {
                k: (P._pack_default(v) if isinstance(v, np.ndarray) else v) for k, v in args.items()}},
                use_bin_type=True)
        frame(f"{method} with random arguments #{i} ({', '.join(sorted(args)) or 'none'})", make, expected)
    for what, msg in [("a list", [1, 2]), ("a string", "act"), ("no method", {"id": 1}),
                      ("method a number", {"id": 1, "method": 5}), ("method None", {"id": 1, "method": None}),
                      ("method 'weights'", {"id": 1, "method": "weights"}),
                      ("method of 10,000 characters", {"id": 1, "method": "m" * 10000}),
                      ("args a list", {"id": 1, "method": "act", "args": [1]}),
                      ("args a string", {"id": 1, "method": "vision", "args": "x"}),
                      ("id of 100,000 characters", {"id": "i" * 100000, "method": "nope"}),
                      ("id a map", {"id": {"a": 1}, "method": "nope"}),
                      ("map keys not strings", {1: 2}),
                      ("nested 50 deep", json.loads("[" * 50 + "]" * 50))]:
        frame(f"request: {what}", msgpack.packb(msg, use_bin_type=True))
    for method in ("act", "vision", "llm", "act_tokens"):
        frame(f"{method}: no arguments", P.request(4, method))
    bad_images = {
        "images of float32": img.astype(np.float32), "images of int64": img.astype(np.int64),
        "images with one view": img[:, :1], "images without colour": img[..., 0], "images 4-D": img[0],
        "images of batch 0": img[:0], "images of batch 17": np.repeat(img[:1], 17, 0),
        "images 7 pixels wide": img[:, :, :7, :7], "images 2000 pixels wide": np.zeros((1, 2, 2000, 8, 3), np.uint8),
        "images a list": img.tolist()[:1], "images a string": "pixels", "images of bool": img > 100}
    for what, v in bad_images.items():
        frame(f"act: {what}", lambda v=v: P.request(5, "act", **{**good, "images": v}))
        if what in ("images of float32", "images of batch 0", "images of batch 17", "images a string"):
            frame(f"vision: {what}", lambda v=v: P.request(6, "vision", images=v))
    bad_proprio = {"proprio NaN": np.full_like(pro, np.nan), "proprio infinite": np.full_like(pro, np.inf),
                   "proprio 1e300 as float64 (overflows float32)": np.full(pro.shape, 1e300),
                   "proprio of 3 columns": pro[:, :3], "proprio for 1 of 2 samples": pro[:1],
                   "proprio of uint8": pro.astype(np.uint8), "proprio a list": pro.tolist(),
                   "proprio float16": pro.astype(np.float16)}
    for what, v in bad_proprio.items():
        ok = what == "proprio float16"
        frame(f"act: {what}", lambda v=v: P.request(7, "act", **{**good, "proprio": v}), ACCEPTED if ok else ERROR_REPLY)
    for what, v in {"instructions missing a sample": ins[:1], "instructions numbers": [1, 2],
                    "instructions of 100,000 characters": ["x" * 100000] * B, "instructions a string": "close",
                    "instructions nested": [["a"], ["b"]]}.items():
        frame(f"act: {what}", lambda v=v: P.request(8, "act", **{**good, "instructions": v}))
    tok = np.zeros((B, 3, 5), np.float32)
    for method in ("llm", "act_tokens"):
        for what, v in {"tokens of the wrong width": tok, "tokens 2-D": tok[0], "tokens of int32": tok.astype(np.int32),
                        "tokens NaN": np.full((B, 4, 4), np.nan, np.float32),
                        "tokens 1e300 as float64": np.full((B, 3, 5), 1e300)}.items():
            frame(f"{method}: {what}", lambda m=method, v=v: P.request(9, m, visual_tokens=v, proprio=pro,
                                                                     instructions=ins))
    for what, arr in [("an array claiming 10^12 elements", {"__ndarray__": b"\0" * 8, "dtype": "float32",
                                                            "shape": [10**6, 10**6]}),
                      ("an array of a negative shape", {"__ndarray__": b"", "dtype": "uint8", "shape": [-1]}),
                      ("an array of dtype complex64", {"__ndarray__": b"\0" * 8, "dtype": "complex64", "shape": [1]}),
                      ("an array of dtype object", {"__ndarray__": b"\0" * 8, "dtype": "object", "shape": [1]}),
                      ("an array whose data is text", {"__ndarray__": "abc", "dtype": "uint8", "shape": [3]}),
                      ("an array of rank 7", {"__ndarray__": b"\0", "dtype": "uint8", "shape": [1] * 7}),
                      ("an array with a bool shape", {"__ndarray__": b"\0", "dtype": "uint8", "shape": [True]})]:
        frame(f"act: images as {what}", msgpack.packb({"id": 10, "method": "act", "args": {
            "images": arr, "proprio": P._pack_default(pro), "instructions": ins}}, use_bin_type=True))
    frame("a frame over max_request_bytes", lambda: P.request(11, "vision", images=np.zeros((16, 2, 256, 256, 3),
                                                                                           np.uint8)), CLOSED)
    return cases


def handshake_cases(server_url: str) -> list[Case]:
    """Bad handshakes: no token, a wrong one, two Authorization headers, more connections than allowed."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    def status(headers: list[tuple[str, str]]) -> int:
        try:
            with connect(server_url, additional_headers=headers, proxy=None, open_timeout=10):
                return 101
        except InvalidStatus as e:
            return e.response.status_code

    def case(what: str, headers, want: int) -> Case:
        """``want``: the status the server gives (another 4xx of the websocket layer is a named refusal too)."""
        def run():
            got = status(headers)
            if got >= 500:
                return SERVER_ERROR, f"HTTP {got}"
            return (ERROR_REPLY if 400 <= got < 500 else ACCEPTED), f"HTTP {got} (the server's own: {want})"
        return Case("frame", what, ERROR_REPLY, run)

    def cap() -> tuple[str, str]:
        held = []
        try:
            for _ in range(8):
                held.append(AuditClient(server_url, TOKEN))
        except GuardVLAError as e:
            return (ERROR_REPLY if "HTTP 503" in str(e) else SERVER_ERROR), str(e)[:200]
        finally:
            for c in held:
                c.close()
        return ACCEPTED, "8 connections held"
    def port_in_use() -> tuple[str, str]:
        port = server_url.rsplit(":", 1)[1]
        return _cli_outcome(["serve", "--model", str(task_checkpoint()), "--port", port, "--token-file", "/dev/null"])

    def port_in_use_with_tokens() -> tuple[str, str]:
        import tempfile as _t

        with _t.NamedTemporaryFile("w", suffix=".tokens", delete=False) as f:
            f.write(f"v {TOKEN}\n")
        port = server_url.rsplit(":", 1)[1]
        return _cli_outcome(["serve", "--model", str(task_checkpoint()), "--port", port, "--token-file", f.name])
    return [Case("frame", "guardvla serve with a token file that is not a file", REFUSED, port_in_use),
            Case("frame", "guardvla serve on a port already in use", REFUSED, port_in_use_with_tokens),
            case("handshake without a token", [], 401), case("handshake with a wrong token",
                                                            [("Authorization", "Bearer wrong-0123456789abc")], 401),
            case("handshake with two Authorization headers", [("Authorization", f"Bearer {TOKEN}"),
                                                              ("Authorization", f"Bearer {TOKEN}")], 400),
            case("handshake with a token of 100,000 characters", [("Authorization", "Bearer " + "t" * 100000)], 401),
            Case("frame", "more connections than the per-client cap", ERROR_REPLY, cap)]


def hostile_cases(work: Path, cfg_args: list[str], service) -> list[Case]:
    """``guardvla verify --remote`` against every hostile mode."""
    key = owner_key(work / "key-good")
    tok = work / "hostile-token"
    tok.write_text(f"verifier {TOKEN}\n")
    cases = []
    for mode, about in MODES.items():
        if mode == "spoiled":  # the generated replies' mode (guardvla_fuzz.generated's hostile surface)
            continue
        expected = ACCEPTED if mode == "honest" else FAILED_TRIALS if mode in ("nan-actions", "huge-actions") else REFUSED

        def run(mode=mode):
            with HostileServer(service, mode, silent_s=20) as hs:
                rc, out, err = cli(["verify", *cfg_args, "--remote", hs.url, "--token-file", str(tok), "--key", str(key),
                                    "--registry", str(work / "hostile-registry.db"),
                                    "--out", str(work / f"hostile-{mode}"), "--set", "guard.verify.remote_timeout_s=10"])
            if rc == 0:
                res = json.loads(out)
                got = json.loads(Path(res["result"]).read_text())
                if got.get("invalid_actions"):
                    return FAILED_TRIALS, f"{got['invalid_actions']} trials invalid, decision {got['decision']}"
                return ACCEPTED, f"decision {got['decision']}"
            err = err.strip()
            if rc == 2 and err and len(err.splitlines()) == 1:
                return REFUSED, err[:300]
            return TRACEBACK, err[-300:]
        cases.append(Case("hostile", f"{mode}: {about}", expected, run))
    return cases


def lost_cases(work: Path, cfg_args: list[str], server_url: str) -> list[Case]:
    """A repeated verification keeps the first one's report; a refused registry add keeps the registry."""
    key = owner_key(work / "key-good")
    tok = work / "lost-token"
    tok.write_text(f"verifier {TOKEN}\n")

    def twice() -> tuple[str, str]:
        out = work / "lost-verify"
        argv = ["verify", *cfg_args, "--remote", server_url, "--token-file", str(tok), "--key", str(key),
                "--registry", str(work / "lost-registry.db"), "--out", str(out)]
        rc1, o1, _ = cli(argv)
        first = (out / "result.json").read_bytes() if (out / "result.json").is_file() else None
        rc2, o2, _ = cli(argv)
        if rc1 != 0 or rc2 != 0 or first is None:
            return TRACEBACK, f"exit codes {rc1}, {rc2}"
        second = Path(json.loads(o2)["result"])
        kept = (out / "result.json").read_bytes() == first and second.parent != out and second.is_file()
        return (ACCEPTED, f"second report in {second.parent.name}") if kept else ("lost", "the first report was overwritten")

    def refused_add() -> tuple[str, str]:
        db = work / "lost-registry-add.db"

        with Registry(db) as reg:
            reg.add("m", key)
        before = cli(["registry", "show", "m", "--registry", str(db)])[1]
        bad = work / "lost-unsigned-key"
        if not bad.exists():
            shutil.copytree(key, bad)
            (bad / "signature.json").unlink()
        outcome = _cli_outcome(["registry", "add", "m", "--key", str(bad), "--registry", str(db)])
        after = cli(["registry", "show", "m", "--registry", str(db)])[1]
        if outcome[0] != REFUSED:
            return outcome
        return (ACCEPTED, "registry unchanged") if before == after else ("lost", "the registry changed")
    return [Case("lost", "the same verification twice into one --out", ACCEPTED, twice),
            Case("lost", "a refused registry add (an unsigned key version)", ACCEPTED, refused_add)]


# --- the audit log -------------------------------------------------------------------------------------------
def audit_log(folder: Path, n: int = 5) -> tuple[Path, list[dict[str, Any]]]:
    """A registry whose log holds ``n`` chained, signed verifications, and their receipts."""
    folder.mkdir(parents=True, exist_ok=True)
    key = folder / "fake-key"
    key.mkdir(exist_ok=True)
    (key / "checksums.json").write_text("{}")
    db, receipts = folder / "log.db", []
    with Registry(db) as reg:
        for i in range(n):
            receipts.append(reg.log_audit(Verdict(suspect=f"s{i}", decision=[CRASHED, COPY][i % 2], rule="fuzz",
                                                  sr=0.5 + i / 10, tau_sr=0.6, mode="local", wic=0.1 * i), key))
    return db, receipts


def _rehash(a) -> None:
    """What an attacker who knows the hash rule does after an edit: recompute every row's hash."""
    prev = GENESIS
    for r in a.execute(f"SELECT {', '.join(CHAIN_FIELDS)} FROM audits ORDER BY id").fetchall():
        h = row_hash(prev, dict(zip(CHAIN_FIELDS, r)))
        a.execute("UPDATE audits SET prev_hash = ?, row_hash = ? WHERE id = ?", (prev, h, r[0]))
        prev = h


def _swap(a) -> None:
    r2, r3 = (a.execute("SELECT suspect, decision, sr, wic FROM audits WHERE id = ?", (i,)).fetchone() for i in (2, 3))
    a.execute("UPDATE audits SET suspect = ?, decision = ?, sr = ?, wic = ? WHERE id = 2", r3)
    a.execute("UPDATE audits SET suspect = ?, decision = ?, sr = ?, wic = ? WHERE id = 3", r2)


LOG_ATTACKS: dict[str, tuple[str, Callable[[Any], None], tuple[str, ...], bool]] = {
    # name: (what, the edit on a connection with the triggers dropped, triggers left out when put back, needs
    # the receipt of the last row) -> the problem audit verify must report
    "replace": ("REPLACE turns the CRASHED audit 1 into COPY", lambda a: a.execute(
        "REPLACE INTO audits (id, at, key_digest, key_path, suspect, decision, record, sr, wic, mode, verifier, "
        "prev_hash, row_hash) SELECT id, at, key_digest, key_path, suspect, 'COPY', record, sr, wic, mode, verifier, "
        "prev_hash, row_hash FROM audits WHERE id = 1"), (), False),
    "delete-middle": ("DELETE of audit 3 and its head", lambda a: (a.execute("DELETE FROM audits WHERE id = 3"),
                                                                   a.execute("DELETE FROM heads WHERE audit_id = 3")),
                      (), False),
    "dropped-trigger": ("the UPDATE trigger dropped", lambda a: None, ("audits_no_update",), False),
    "altered-trigger": ("the DELETE trigger replaced by one that never fires", lambda a: a.execute(
        "CREATE TRIGGER audits_no_delete BEFORE DELETE ON audits WHEN 0 BEGIN SELECT 1; END"), ("audits_no_delete",),
        False),
    "reorder": ("audits 2 and 3 swap their contents", _swap, (), False),
    "rehash-chain": ("audit 1 made COPY and every hash recomputed", lambda a: (
        a.execute("UPDATE audits SET decision = 'COPY' WHERE id = 1"), _rehash(a)), (), False),
    "append-forged": ("a forged COPY row appended, hashes recomputed", lambda a: (a.execute(
        "INSERT INTO audits (id, at, key_digest, key_path, suspect, decision, record, mode, verifier) VALUES "
        "(6, 'x', 'd', 'k', 'forged', 'COPY', '{}', 'local', '')"), _rehash(a)), (), False),
    "cut-tail": ("the last audit and its head deleted (shown by its receipt)", lambda a: (
        a.execute("DELETE FROM audits WHERE id = 5"), a.execute("DELETE FROM heads WHERE audit_id = 5")), (), True),
}


def tamper(db: Path, name: str) -> None:
    """Apply LOG_ATTACKS[name] as someone with write access to the file would: drop the triggers, edit, put the
    triggers back (but those the attack leaves out)."""
    import sqlite3

    _what, edit, leave_out, _receipt = LOG_ATTACKS[name]
    a = sqlite3.connect(str(db), isolation_level=None)
    for (t,) in a.execute("SELECT name FROM sqlite_master WHERE type = 'trigger'").fetchall():
        a.execute(f"DROP TRIGGER {t}")
    edit(a)
    for t, sql in TRIGGERS.items():
        if t not in leave_out:
            a.execute(sql)
    a.close()


def tamper_cases(work: Path) -> list[Case]:
    def case(name: str) -> Case:
        what, _edit, _leave, needs_receipt = LOG_ATTACKS[name]

        def run() -> tuple[str, str]:
            db, receipts = audit_log(work / f"tamper-{name}")
            rc_file = db.parent / "receipt.json"
            rc_file.write_text(json.dumps(receipts[-1]))
            rc0, _o, _e = cli(["audit", "verify", "--registry", str(db), "--receipt", str(rc_file)])
            if rc0 != 0:
                return TRACEBACK, "the untouched log did not verify"
            tamper(db, name)
            argv = ["audit", "verify", "--registry", str(db)] + (["--receipt", str(rc_file)] if needs_receipt else [])
            rc, out, err = cli(argv)
            if rc == 1:
                return DETECTED, "; ".join(json.loads(out)["problems"])[:300]
            return (ACCEPTED if rc == 0 else TRACEBACK), (err or out)[-200:]
        return Case("tamper", f"{name}: {what}", DETECTED, run)
    return [case(n) for n in LOG_ATTACKS]


# --- the run --------------------------------------------------------------------------------------------------
def generated_context(work: Path, server_url: str, service: AuditService) -> dict[str, Any]:
    """What guardvla_fuzz.generated's surfaces need: a key with an exact-test section, a signed log, a LeRobot
    data set, and ``send`` (one frame to the live server, its outcome as frame_cases reads it)."""
    from guardvla_fuzz import generated as G

    send = frame_sender(server_url)
    openpi = build_server(task_checkpoint(), {TOKEN: "fuzzer"}, ServerConfig(port=0, protocol="openpi"),
                          log_event=lambda e: None).start()
    pconn: dict[str, Any] = {}

    def send_openpi(data: bytes) -> tuple[str, str]:
        from guardvla.audit import openpi as O
        from websockets.sync.client import connect

        try:
            if pconn.get("ws") is None:
                pconn["ws"] = connect(openpi.url, additional_headers={"Authorization": f"Api-Key {TOKEN}"},
                                      max_size=64 * 2**20, compression=None, proxy=None, open_timeout=30)
                pconn["ws"].recv(timeout=30)  # the metadata frame
            pconn["ws"].send(data)
            rep = pconn["ws"].recv(timeout=60)
        except Exception as e:  # noqa: BLE001 - a closed or dead connection
            pconn["ws"] = None
            return (CLOSED if "1009" in str(e) else SERVER_ERROR), f"{type(e).__name__}: {str(e)[:160]}"
        if isinstance(rep, str):
            return (SERVER_ERROR if rep.startswith("internal") else ERROR_REPLY), rep[:200]
        try:
            obj = O.unpack(rep, finite=False)
        except P.ProtocolError as e:
            return SERVER_ERROR, f"an unreadable reply: {e}"
        err = obj.get("error") if isinstance(obj.get("error"), dict) else {}
        return (SERVER_ERROR if err.get("code") == "internal" else ACCEPTED), str(err.get("message", ""))[:200]

    db, _ = audit_log(work / "gen-log")
    spoil: dict[str, Any] = {"fn": None}
    hostile = HostileServer(service, "spoiled", spoil=lambda m, rid, res: spoil["fn"](m, rid, res)).start()
    return {"work": work, "key": G.evidence_key(owner_key(work / "key-good"), work / "gen-key-good"), "log": db,
            "dataset": G.lerobot_set(work / "gen-lerobot"), "send": send, "spoil": spoil,
            "hostile_url": hostile.url, "hostile": hostile, "token": TOKEN, "send_openpi": send_openpi,
            "servers": [hostile, openpi]}


def run(work: Path, out: Path, kinds: tuple[str, ...] = KINDS, seed: int = 0, command: str = "",
        on_case: Callable[[dict], None] | None = None, generated: int = 0) -> dict[str, Any]:
    """Every case of ``kinds``, and ``generated`` hypothesis-drawn cases per surface of guardvla_fuzz.generated;
    writes ``out`` (atomically) at the end with the totals and the machine."""
    work.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    t0 = time.time()
    cfg_args = ["--preset", "smoke", "--set", f"output_dir={work / 'runs'}", "--set", f"cache_dir={work / 'cache'}",
                "--set", "env.image_size=96", "--no-progress"]
    scfg = ServerConfig(port=0, max_batch=16, max_request_bytes=4 * 2**20, max_connections_per_client=4)
    server = build_server(task_checkpoint(), {TOKEN: "fuzzer"}, scfg, log_event=lambda e: None).start()
    rows: list[dict[str, Any]] = []
    try:
        service = AuditService(LocalSuspect(from_pretrained(task_checkpoint())), ServerConfig())
        builders = {"checkpoint": lambda: checkpoint_cases(work, rng), "dataset": lambda: dataset_cases(work, rng),
                    "key": lambda: key_cases(work, rng), "config": lambda: config_cases(work),
                    "token": lambda: token_cases(work), "registry": lambda: registry_cases(work),
                    "frame": lambda: frame_cases(server.url, rng) + handshake_cases(server.url),
                    "hostile": lambda: hostile_cases(work, cfg_args, service),
                    "lost": lambda: lost_cases(work, cfg_args, server.url), "tamper": lambda: tamper_cases(work)}
        for kind in kinds:
            for case in builders[kind]():
                t = time.time()
                observed, message = case.run()
                row = {"kind": case.kind, "input": case.input, "expected": case.expected, "observed": observed,
                       "ok": observed == case.expected, "message": message, "seconds": round(time.time() - t, 3)}
                rows.append(row)
                if on_case:
                    on_case(row)
        if generated:
            from guardvla_fuzz import generated as G

            ctx = generated_context(work, server.url, service)
            try:
                for surface in G.SURFACES:
                    for row in G.cases(surface, generated, seed, ctx):
                        rows.append(row)
                        if on_case:
                            on_case(row)
            finally:
                for srv in ctx["servers"]:
                    srv.stop()
        alive = _alive(server.url)
    finally:
        server.stop()
    for r in rows:  # the scratch folder's absolute path is the machine's, not the result's
        for f in ("input", "message"):
            r[f] = str(r[f]).replace(str(work.resolve()), "<work>").replace(str(work), "<work>")
    rec = {"benchmark": "fuzz", "command": command, "seed": seed, "machine": machine_record(),
           "minutes": (time.time() - t0) / 60, "cases_total": len(rows),
           "tracebacks": sum(r["observed"] == TRACEBACK for r in rows),
           "accepted_bad": sum(r["observed"] == ACCEPTED and r["expected"] != ACCEPTED for r in rows),
           "server_errors": sum(r["observed"] == SERVER_ERROR for r in rows),
           "lost": sum(r["observed"] == "lost" for r in rows),
           "undetected_tampers": sum(r["observed"] == "undetected" for r in rows),
           "generated_cases": sum(bool(r.get("generated")) for r in rows),
           "not_as_expected": sum(not r["ok"] for r in rows),
           "server_answering_after": alive,
           "by_kind": {k: {"cases": sum(r["kind"] == k for r in rows),
                           "ok": sum(r["ok"] for r in rows if r["kind"] == k),
                           "generated": sum(r["kind"] == k and bool(r.get("generated")) for r in rows)}
                       for k in dict.fromkeys([*kinds, *(r["kind"] for r in rows)])},
           "cases": rows}
    atomic_write_json(out, rec)
    return rec


def _alive(url: str) -> bool:
    """The server still answers info and a valid act after everything."""
    try:
        with AuditClient(url, TOKEN, timeout=60) as c:
            ok = c.call("info").get("protocol") is not None
            img = np.zeros((1, len(K.IMAGE_KEYS), 96, 96, 3), np.uint8)
            a = c.call("act", images=img, proprio=np.zeros((1, K.PROPRIO_DIM), np.float32), instructions=["x"])
            return ok and a["actions"].shape[0] == 1
    except GuardVLAError:
        return False


def table(rec: dict[str, Any]) -> str:
    lines = ["| kind | cases | of them generated | as expected |", "|---|---:|---:|---:|"]
    lines += [f"| {k} | {v['cases']} | {v.get('generated', 0)} | {v['ok']} |" for k, v in rec["by_kind"].items()]
    lines.append(f"| **all** | **{rec['cases_total']}** | **{rec.get('generated_cases', 0)}** | "
                 f"**{rec['cases_total'] - rec['not_as_expected']}** |")
    return "\n".join(lines)


__all__ = ["Case", "KINDS", "LOG_ATTACKS", "run", "table", "cli", "owner_key", "spoilers", "tamper", "audit_log",
           "task_checkpoint"]


def summary_table(r: dict) -> str:
    """The fuzz study by kind (table) with its totals."""
    m = r["machine"]
    return (table(r) + f"\n\ntracebacks {r['tracebacks']}, accepted bad {r['accepted_bad']}, server errors "
            f"{r['server_errors']}, lost {r['lost']}, undetected tampers {r.get('undetected_tampers', 0)} (seed "
            f"{r['seed']}); the server answering after all of it: "
            f"{'yes' if r['server_answering_after'] else 'no'}. `{r['command']}` ({r['minutes']:.1f} min on {m['cpu']}).")
