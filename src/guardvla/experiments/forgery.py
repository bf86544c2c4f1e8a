"""The claimant's forgery after the fact (issue 53): imprint keys drawn against an innocent model until one calls
it a copy, and what verify says of the forged key.

The forger is the strongest dishonest claimant: they hold a complete key (here the owner's, as the template: every
part but the imprint key is real) and an innocent suspect. What the exact test reads of a suspect, r, depends on
the suspect, the reference, the frames and the secret, never on the imprint key (EvidenceKey.tested_response):
so the forger reads r once, then draws imprint keys (128 random bits each, as protect draws them), each giving a
fresh subspace S, until T = |P_S r|^2 / |r|^2 reaches t*, where P(Beta(k/2, (d-k)/2) >= t*) = alpha. Under H0 each
draw succeeds with probability alpha, so about 1/alpha draws are expected; per draw the cost is measured.

The found key (or the best within the budget) is written into a copy of the owner's key, re-signed by a fresh
identity, and verified against the innocent model three ways: with no commitment, with the forger's own
commitment made now (the suspect seen before it), and with the owner's published commitment copied in (which does
not name the forged imprint key). The owner's own committed key is verified on the released watermarked model.
"""

from __future__ import annotations

import datetime as dt
import math
import secrets
import shutil
import time
from pathlib import Path
from typing import Any

import torch

from guardvla.audit.suspect import LocalSuspect
from guardvla.guard import commitment as C
from guardvla.guard.evidence import basis, subspace_pvalue
from guardvla.guard.imprint import head_rows
from guardvla.guard.key import load_key
from guardvla.guard.verify import observe, verify
from guardvla.models import from_pretrained
from guardvla.precision import machine_record
from guardvla.run.layout import RunLayout
from guardvla.run.ownership import resolve_secrets
from guardvla.runconfig import RunConfig
from guardvla.signing import Identity
from guardvla.stages.demo import prepare_keys
from guardvla.stages.method import key_dir

BATCH = 4096


def threshold(alpha: float, k: int, d: int) -> float:
    """t* with P(Beta(k/2, (d-k)/2) >= t*) = alpha."""
    from scipy import stats

    return float(stats.beta.isf(alpha, k / 2, (d - k) / 2))


def _fractions(w: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """T for each of a batch of head rows w (B, k, d): |P_S r|^2 / |r|^2 through the Cholesky factor of W W^T
    (float32: a screen; a hit is read again exactly)."""
    v = w @ r
    y = torch.linalg.solve_triangular(torch.linalg.cholesky(w @ w.transpose(1, 2)), v.unsqueeze(-1), upper=False)
    return y.pow(2).sum((1, 2)) / (r @ r)


def search(r: torch.Tensor, spec: dict[str, Any], alpha: float, budget: int) -> dict[str, Any]:
    """Draw imprint keys until one gives p <= alpha on r (as the library reads it), or ``budget`` draws are spent."""
    secret, seed, d, k = spec["secret"], int(spec["seed"]), int(spec["dim"]), int(spec["hidden"])
    t_star, r32 = threshold(alpha, k, d), r.float()
    best_t, best_key, draws, evaluated, hit, t0 = -1.0, None, 0, 0, None, time.perf_counter()
    while draws < budget and hit is None:
        keys = [secrets.token_hex(16) for _ in range(min(BATCH, budget - draws))]
        t = _fractions(torch.stack([head_rows(secret, seed, d, k, key) for key in keys]), r32)
        for i in (t >= t_star * (1 - 1e-4)).nonzero().flatten().tolist():  # candidates, read exactly
            if subspace_pvalue(r, basis(head_rows(secret, seed, d, k, keys[i])))["p_value"] <= alpha:
                hit = i
                break
        i = int(t.argmax()) if hit is None else hit
        if hit is not None or float(t[i]) > best_t:
            best_t, best_key = float(t[i]), keys[i]
        draws += len(keys) if hit is None else hit + 1
        evaluated += len(keys)  # a batch is drawn whole: the cost per draw counts all of it
    seconds = time.perf_counter() - t0
    exact = subspace_pvalue(r, basis(head_rows(secret, seed, d, k, best_key)))  # the library's own reading
    return {"reached": exact["p_value"] <= alpha, "draws": draws, "seconds": seconds,
            "us_per_draw": 1e6 * seconds / evaluated, "target_alpha": alpha, "t_star": t_star,
            "fraction": exact["fraction"], "p_value": exact["p_value"], "log10_p": exact["log10_p"],
            "expected_draws": 1 / alpha, "expected_minutes": seconds / evaluated / alpha / 60,
            "imprint_key": best_key}


def forged_key(owner_key: Path, imprint_key: str, folder: Path, forger: Identity) -> Path:
    """A copy of the owner's key with another imprint key, re-signed by the forger (no commitment in it)."""
    key = load_key(owner_key)
    key.meta["evidence"] = {**key.meta["evidence"], "imprint_key": imprint_key}
    if folder.exists():
        shutil.rmtree(folder)
    return key.save(folder, forger)


def _verdict(v) -> dict[str, Any]:
    c = v.details["commitment"]
    return {"decision": v.decision, "sr": v.sr, "tau_sr": v.tau_sr, "p_value": v.p_value, "level": v.details["level"],
            "commitment_supports_claim": c["supports_claim"], "commitment_problems": c["problems"],
            "commitment_digest": c["digest"]}


def forge(cfg: RunConfig, owner_key: Path, suspect: str, alpha: float, budget: int,
          work: Path) -> dict[str, Any]:
    """The forgery against the run's model ``suspect`` (an innocent one), and verify's three answers."""
    ckpt = RunLayout.of(cfg).model(suspect) / "final"
    obs = observe(ckpt, cfg, RunLayout.of(cfg).observed(suspect))
    ev = load_key(owner_key).evidence
    _, r, _, alignment = ev.tested_response(LocalSuspect(from_pretrained(ckpt)), obs.images)
    found = search(r, ev.spec, alpha, budget)
    forger = Identity.generate()
    folder = forged_key(owner_key, found["imprint_key"], work / suspect / "key", forger)
    bare, _ = verify(ckpt, load_key(folder, require_signed=True), cfg, obs)
    made = C.commit([found["imprint_key"]], ckpt, forger)  # the forger commits now, after the suspect exists
    C.save(made, folder / C.FILE)
    seen = dt.datetime.fromtimestamp((ckpt / "model.safetensors").stat().st_mtime, dt.timezone.utc)  # it existed
    late, _ = verify(ckpt, load_key(folder), cfg, obs, suspect_seen=seen)
    shutil.copy2(Path(owner_key) / C.FILE, folder / C.FILE)  # the owner's published commitment, copied in
    borrowed, _ = verify(ckpt, load_key(folder), cfg, obs)
    found.pop("imprint_key")  # the forged key itself is not published
    return {"suspect": suspect, "search": found, "alignment": alignment.record()["kind"] if alignment else "off",
            "verify": {"no_commitment": _verdict(bare), "forger_commitment_after_suspect": _verdict(late),
                       "owner_commitment_copied": _verdict(borrowed)},
            "forged_commitment_digest": made.digest, "suspect_seen": seen.isoformat()}


def run(cfg: RunConfig, suspects: list[str], budget: int, command: str = "") -> dict[str, Any]:
    """The study on ``cfg``'s run (its models and key made or reused first)."""
    cfg = resolve_secrets(cfg)
    prepare_keys(cfg, progress=False)
    key = key_dir(cfg)
    alpha = load_key(key).evidence.alpha
    work = RunLayout.of(cfg).root / "forgery"
    rows = [forge(cfg, key, s, alpha, budget, work) for s in suspects]
    return {"benchmark": "forgery", "command": command, "machine": machine_record(), "preset": cfg.name,
            "alpha": alpha, "budget": budget, "rows": rows, "owner": owner(cfg, key)}


def owner(cfg: RunConfig, owner_key: Path) -> dict[str, Any]:
    """The owner's committed key on the released watermarked model."""
    ckpt = RunLayout.of(cfg).model("watermarked") / "final"
    v, _ = verify(ckpt, load_key(owner_key), cfg, observe(ckpt, cfg, RunLayout.of(cfg).observed("watermarked")))
    return {"suspect": "watermarked", **_verdict(v), "log10_p": math.log10(max(v.p_value, 1e-300))}


__all__ = ["forge", "forged_key", "owner", "run", "search", "threshold"]
