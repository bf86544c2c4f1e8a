"""Phase III, swap-and-detect (Algorithm 2), and the benign-mode observations it runs on.

``observe`` runs N benign-mode trials per task and keeps the observations at the first S policy calls of every
trial. Those observations are the trigger queries: the action head is swapped out in trigger mode, so the
trajectories come from the benign run. ``score`` swaps P_b -> P_t and H_a -> H_c and returns one watermark
probability per query. ``verify`` gates on SR, reads WIC, and decides CRASHED / UNWATERMARKED / COPY.

A suspect is a checkpoint folder or, for a provider who shares no weights, an audit server URL (``ws://...``,
guardvla.audit): the same steps then run through the server's act / vision / llm calls, P_t and H_c stay here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from guardvla import constants as K
from guardvla.audit.client import InferSuspect, RemoteSuspect, connect
from guardvla.audit.suspect import LocalSuspect, Suspect, probe_views, suspect_trigger_scores
from guardvla.carriers import available_carriers, carrier_class
from guardvla.config import GuardVLAError
from guardvla.runconfig import RunConfig
from guardvla.evaluation.rollout import evaluate, is_remote
from guardvla.guard import thresholds as T
from guardvla.guard.align import Alignment
from guardvla.guard.commitment import status as commitment_status
from guardvla.guard.imprint import view_indices
from guardvla.guard.key import OwnershipKey, base_suite, suite_id
from guardvla.guard.trigger import Frames, with_secret
from guardvla.guard.verdict import CRASHED, RULE_EXACT, RULE_SR_ONLY, RULE_WIC, Thresholds, Verdict, decide
from guardvla.io import atomic_save, atomic_write_json, sha256_file
from guardvla.models import VLA, from_pretrained
from guardvla.run.ownership import PUBLIC_SECRETS, secret_strength

EVOLUTION_POINTS = (10, 20, 50, 100, 200, 500, 1000, 2000, 5000)


@dataclass
class Observed:
    """A model's benign-mode run: the SR record and the recorded query observations."""

    sr: dict[str, Any]
    images: np.ndarray  # uint8 (M, NV, H, W, 3)
    proprio: np.ndarray  # raw (M, PROPRIO_DIM)
    instructions: list[str]
    tasks: list[str]

    def save(self, folder: Path) -> None:
        atomic_save(folder / "queries.npz", lambda tmp: np.savez_compressed(
            tmp, images=self.images, proprio=self.proprio, instructions=np.array(self.instructions),
            tasks=np.array(self.tasks)), suffix=".npz")
        atomic_write_json(folder / "benign.json", self.sr)

    @classmethod
    def load(cls, folder: Path) -> "Observed":
        z = np.load(folder / "queries.npz")
        return cls(json.loads((folder / "benign.json").read_text()), z["images"], z["proprio"],
                   [str(s) for s in z["instructions"]], [str(s) for s in z["tasks"]])


def eval_config(cfg: RunConfig):
    return dataclasses.replace(cfg.eval, episodes_per_task=cfg.guard.verify.episodes_per_task,
                               expert_reference=False, videos=0)


def same_stamp(saved: dict | None, stamp: dict) -> bool:
    """Observations are reusable when everything matches and the checkpoints are the same files (a run may
    link another run's model folder)."""
    if not saved:
        return False
    a, b = dict(saved), dict(stamp)
    ca, cb = a.pop("checkpoint", None), b.pop("checkpoint")
    return a == b and ca is not None and Path(ca).resolve() == Path(cb).resolve()


def observe(model_path: Path | str, cfg: RunConfig, cache: Path | None = None, token: str | None = None,
            progress: bool = False, desc: str = "benign mode") -> Observed:
    """Benign mode: N trials per task, S recorded queries per trial (cached in ``cache`` when given);
    ``model_path`` may be an audit server URL (``token``: its bearer token)."""

    ev_cfg = eval_config(cfg)
    stamp = {"checkpoint": str(model_path), "eval": ev_cfg.to_dict(), "steps_per_trial": cfg.guard.verify.steps_per_trial,
             "tasks": list(cfg.env.tasks), "image_size": cfg.env.image_size}
    if cache is not None and (cache / "queries.npz").is_file() and (cache / "benign.json").is_file():
        obs = Observed.load(cache)
        if same_stamp(obs.sr.get("stamp"), stamp):
            return obs
    res = evaluate(model_path if is_remote(model_path) else Path(model_path), cfg.env.backend, cfg.env.tasks, ev_cfg,
                   cfg.env.image_size, record_queries=cfg.guard.verify.steps_per_trial, token=token,
                   remote_timeout_s=cfg.guard.verify.remote_timeout_s, progress=progress, desc=desc)
    q = res.pop("queries")
    res["stamp"] = stamp
    obs = Observed(res, np.stack([np.stack([r[k] for k in K.IMAGE_KEYS]) for r in q]).astype(np.uint8),
                   np.stack([r[K.PROPRIO] for r in q]).astype(np.float32), [r[K.INSTRUCTION] for r in q],
                   [r["task"] for r in q])
    if cache is not None:
        for old in cache.glob("scores-*.npy"):  # scores of the observations this run replaces
            old.unlink()
        obs.save(cache)
    return obs


def query_frames(model: VLA | None, obs: Observed, key: OwnershipKey, trigger_input: str | None = None) -> Frames:
    """The suspect's own preprocessing of the recorded observations, with the owner's secret embedded when the
    key's trigger input (or ``trigger_input``, a study's other one) is 'secret' (``model`` None: raw proprio, for
    a remote suspect that normalises it)."""
    images = torch.from_numpy(obs.images).permute(0, 1, 4, 2, 3).contiguous()
    proprio = torch.as_tensor(obs.proprio)
    if model is not None and model.normalizer is not None:
        proprio = model.normalizer.normalize_proprio(proprio).float()
    frames = Frames(images, proprio, list(obs.instructions))
    if (trigger_input or key.cotrain.trigger_input) == "secret":
        carrier = key.carrier()
        secret = key.meta["owner_secret"]
        frames = with_secret(frames, lambda x: carrier.embed(x, secret),
                             view_indices(key.meta["views"]))
    return frames


def secret_warnings(key: OwnershipKey) -> list[str]:
    """A key whose secret anyone could embed: the paper's public message, or a keyed carrier with a short key."""
    meta = key.meta
    strength = meta.get("secret_strength") or secret_strength(
        meta.get("owner_secret", ""), int((meta.get("carrier_config") or {}).get("key", 0)),
        carrier_class(meta["carrier"]).keyed if meta.get("carrier") in available_carriers() else True)
    if not strength.get("low_entropy"):
        return []
    return [f"this key's secret is guessable (message of {strength['message_bits']} bits"
            + (", the paper's public one" if meta.get("owner_secret") in PUBLIC_SECRETS else "")
            + f", carrier key of {strength['carrier_key_bits']} bits): anyone can embed it, and the invariance "
            "attack needs nothing leaked; protect with a drawn secret (guard.owner_secret=draw, guard.carrier_key=draw)"]


def score(model: VLA | Path | Suspect, key: OwnershipKey, obs: Observed, cache: Path | None = None,
          alignment: Alignment | None = None) -> np.ndarray:
    """Per-query watermark probabilities of a model in trigger mode, through the suspect's calls (a local model
    through LocalSuspect: one path for local and remote suspects) (read from / written to ``cache``, a .npy
    file that must belong to this model, these observations and this key's trigger modules). ``alignment``: P_t
    reads the suspect's features through it (mapped into the reference's coordinates, guard/align.py)."""
    if cache is not None and cache.is_file():
        s = np.load(cache)
        if len(s) == len(obs.images):
            return s
    aligned = alignment is not None and not alignment.identity
    projector = nn.Sequential(alignment.module(), key.projector) if aligned else key.projector
    if not isinstance(model, Suspect):  # a local model is scored through the same four calls as a remote one
        model = LocalSuspect(from_pretrained(model) if not isinstance(model, VLA) else model)
    key.check_compatible(model.architecture(), wider_vision=aligned)
    f = query_frames(None, obs, key)
    s = suspect_trigger_scores(model, projector, key.head, f.images.permute(0, 1, 3, 4, 2).numpy(),
                               f.proprio.numpy(), f.instructions)
    if cache is not None:
        atomic_save(cache, lambda tmp: np.save(tmp, s), suffix=".npy")
    return s


def evolution(scores: np.ndarray) -> list[dict[str, float]]:
    """Running WIC and its Hoeffding 95% half-width as queries accumulate."""
    c = np.cumsum(scores)
    pts = [m for m in EVOLUTION_POINTS if m < len(scores)] + [len(scores)]
    return [{"queries": m, "wic": float(c[m - 1] / m), "halfwidth95": T.hoeffding_halfwidth(m)} for m in pts]


NO_ROOM = 0.99
"""A tau_wic at or above this leaves a suspect no room to be claimed: verify says so (an UNWATERMARKED there is
'cannot tell', not 'innocent')."""


def thresholds_for_suspect(key: OwnershipKey, cfg: RunConfig, views: int) -> tuple[str, Thresholds, list[str]]:
    """(the verification condition, the key's thresholds for it, warnings where they were calibrated otherwise):
    the run's suite, and the number of views the suspect reads when it is not the run's models' (``views``);
    the thresholds are the strictest of the condition's own and its covering ones (OwnershipKey.covering)."""
    own = int(cfg.model.views)
    suite = suite_id(cfg.env, None if views == own else views)
    th = max([key.thresholds_for(suite), *key.covering(suite)], key=lambda t: t.tau_wic)
    warn = []
    if th.suite is None:
        warn.append("this key's thresholds do not record the suite they were calibrated on (a key from before "
                    "suites were recorded): recalibrate it (guardvla calibrate) to have them checked")
    elif base_suite(th.suite) != base_suite(suite):
        warn.append(f"tau_wic was calibrated on {th.suite}, not on the verification suite {suite}: scores "
                    "depend on the scenes, so the false-claim bound does not hold here; calibrate the key on this "
                    "suite (guardvla calibrate --suite-tasks ...)")
    calibrated_views = own if th.views is None else th.views
    if calibrated_views != views:
        warn.append(f"tau_wic was calibrated on null models that read {calibrated_views} camera view(s); this "
                    f"suspect reads {views}, and innocent scores differ with the input: calibrate the key on null "
                    f"models changed the same way (guardvla calibrate --null-attack finetune "
                    f"--null-option views={views})")
    if th.tau_wic >= NO_ROOM:
        warn.append(f"tau_wic {th.tau_wic:.4f}: the null models' scores here reach 1, so no WIC can exceed it; "
                    "UNWATERMARKED under these thresholds means the key cannot tell, not that the suspect is "
                    "innocent (more null models, or co-training on such inputs, may separate them)")
    return suite, th, warn


INFER_ONLY_ACCESS = ("infer only (actions for observations): the success-rate gate runs, trigger mode does not "
                     "(the exact test, the WIC and the behaviour-level watermark all swap P_t in, which needs the "
                     "module calls vision and llm or act_tokens); no ownership claim can be made through this access")


def verify_infer_only(suspect: str, key: OwnershipKey, cfg: RunConfig, obs: Observed | None = None,
                      name: str | None = None, token: str | None = None,
                      progress: bool = False) -> tuple[Verdict, np.ndarray]:
    """A suspect that offers openpi's ``infer`` alone: benign-mode rollouts through it and the SR gate;
    the decision is CRASHED below tau_sr and INCONCLUSIVE otherwise (never UNWATERMARKED: nothing was tested)."""
    views = len(K.IMAGE_KEYS)  # an openpi observation carries both views
    suite, th, warn = thresholds_for_suspect(key, cfg, views)
    obs = obs if obs is not None else observe(suspect, cfg, token=token, progress=progress)
    n = obs.sr["episodes"]
    tau_s = th.tau_sr(n)
    verdict = Verdict(
        suspect=name or str(suspect), decision=decide(obs.sr["sr"], tau_s), rule=RULE_SR_ONLY, sr=obs.sr["sr"],
        tau_sr=tau_s, mode="remote-infer", tau_wic=th.tau_wic, warnings=warn,
        timings={"rollout_seconds": float(obs.sr["wall_seconds"]),
                 "rollout_steps_per_second": obs.sr.get("rollout_steps_per_second")},
        details={"checkpoint": str(suspect), "key": str(key.path), "evidence_access": INFER_ONLY_ACCESS,
                 "sr_ci95": obs.sr["ci95"], "rollouts": n, "invalid_actions": int(obs.sr.get("invalid_actions", 0)),
                 "p_min": th.p_min, "log10_p": None, "evidence": None, "verification_suite": suite,
                 "suspect_views": views, "per_task": {t: {"sr": v["sr"]} for t, v in obs.sr["per_task"].items()}})
    return verdict, np.zeros(0, np.float32)


NO_EXACT_TEST = ("this key has no exact test: the paper's WIC rule commits to nothing, so a claimant who trains "
                 "trigger modules after seeing a suspect can match it; its COPY is no false-claim bound (use a key "
                 "with an imprint key, committed before release)")


def suspect_identity(suspect: Path | str) -> str:
    """What the audit log counts repeated verifications by: sha256 of a local suspect's weights (a renamed copy is
    the same suspect), an audit server's URL."""
    if is_remote(suspect):
        return str(suspect)
    w = Path(suspect) / "model.safetensors"
    return f"sha256:{sha256_file(w)}" if w.is_file() else str(suspect)


def verify(suspect: Path | str, key: OwnershipKey, cfg: RunConfig, obs: Observed | None = None,
           name: str | None = None, cache: Path | None = None,
           token: str | None = None, progress: bool = False,
           suspect_seen: dt.datetime | None = None, trusted_tsa: tuple[bytes, ...] = (),
           earlier: int = 0) -> tuple[Verdict, np.ndarray]:
    """Algorithm 2 on one suspect (a checkpoint folder, or an audit server URL with its ``token``); returns the
    verdict and its per-query scores (``cache``: see score). The record says whether the key's imprint key was
    committed to (guard/commitment.py; ``trusted_tsa``: PEM certificates of the timestamp authorities whose time
    is taken), and with ``suspect_seen`` (when the suspect first appeared) whether that commitment predates it.

    Every test is counted: the K imprint keys the release committed to, times this and the ``earlier``
    verifications of the same suspect under the same key (the audit log's count, Registry.earlier): the exact test
    decides at alpha / (K * (earlier + 1)) (Bonferroni)."""

    if not key.calibrated:
        raise GuardVLAError(f"ownership key {key.path} is not calibrated: run `guardvla calibrate` first")
    remote = is_remote(suspect)
    if remote:  # the interface check, before any rollout; scoring opens a fresh connection after them
        with connect(suspect, token, timeout=cfg.guard.verify.remote_timeout_s) as probe:
            infer_only = isinstance(probe, InferSuspect)
            if not infer_only:
                key.check_compatible(probe.architecture(), wider_vision=key.evidence is not None)
                views, probe_warn = probe_views(probe, cfg.env.image_size)  # measured, not taken on its word
        if infer_only:  # after the probe's connection is closed: the rollouts open their own
            return verify_infer_only(suspect, key, cfg, obs, name, token, progress)
    else:
        model = from_pretrained(suspect)
        key.check_compatible(model, wider_vision=key.evidence is not None)
        views, probe_warn = int(model.cfg.views), []  # the loaded model reads what its config says
    suite, th, warn = thresholds_for_suspect(key, cfg, views)
    committed = commitment_status(key.commitment_path, key.imprint_key, suspect_seen, trusted_tsa)
    warn = probe_warn + warn + secret_warnings(key) + ([] if committed["supports_claim"] or key.evidence is None
                                                       else [f"commitment: {p}" for p in committed["problems"]])
    obs = obs if obs is not None else observe(suspect, cfg, token=token, progress=progress)
    t_roll = float(obs.sr["wall_seconds"])
    t1 = time.time()
    ev = key.evidence
    evidence = None
    alignment = None
    with (RemoteSuspect(suspect, token, timeout=cfg.guard.verify.remote_timeout_s) if remote
          else contextlib.nullcontext(LocalSuspect(model))) as client:
        if ev is not None:  # first: its alignment (fitted on plain frames) also feeds P_t
            evidence, alignment = ev.measure_aligned(client, obs.images)
        t_ev = time.time() - t1
        s = score(client, key, obs, cache, alignment)
        t_trig = time.time() - t1 - t_ev
    n, sr = obs.sr["episodes"], obs.sr["sr"]
    tau_s = th.tau_sr(n)
    wic = float(s.mean())
    wic_decision = decide(sr, tau_s, wic=wic, tau_wic=th.tau_wic)
    if earlier < 0:
        raise GuardVLAError(f"earlier verifications must be >= 0, got {earlier}")
    keys_tested = max(1, int(committed["imprint_keys"]))  # every imprint key the release committed to is a test
    tests = keys_tested * (int(earlier) + 1)  # and so is every earlier verification of this suspect, this key
    level = evidence["alpha"] / tests if evidence is not None else None
    if evidence is not None:
        decision = decide(sr, tau_s, p_value=evidence["p_value"], alpha=level, committed=committed["supports_claim"])
        rule = RULE_EXACT.format(method=evidence["method"], tests=tests)
    else:
        decision, rule = wic_decision, RULE_WIC
        warn.append(NO_EXACT_TEST)
        if th.rule == "floor":
            warn.append("this key has no exact test, and its tau_wic is the floor alone (calibration rule 'floor', "
                        "no null model): the decision carries no false-claim bound; calibrate it with rule 'null'")
    invalid = int(obs.sr.get("invalid_actions", 0))
    if invalid:
        warn.append(f"{invalid} of {n} benign-mode trials ended on a non-finite or out-of-range action (each "
                    f"counted as a failure)")
    per_task = {}
    for task in dict.fromkeys(obs.tasks):
        m = np.array([t == task for t in obs.tasks])
        per_task[task] = {"sr": obs.sr["per_task"][task]["sr"], "wic": float(s[m].mean()),
                          "invalid_actions": int(obs.sr["per_task"][task].get("invalid_actions", 0))}
    verdict = Verdict(
        suspect=name or str(suspect), decision=decision, rule=rule, sr=sr, tau_sr=tau_s,
        mode="remote" if remote else "local", p_value=evidence["p_value"] if evidence else None,
        alpha=evidence["alpha"] if evidence else None, rank_p=T.rank_p_value(wic, th.null_wics), wic=wic,
        tau_wic=th.tau_wic, queries=evidence["queries"] if evidence else int(len(s)), warnings=warn,
        timings={"rollout_seconds": t_roll, "trigger_seconds": t_trig, "evidence_seconds": t_ev,
                 "rollout_steps_per_second": obs.sr.get("rollout_steps_per_second")},
        details={
            "checkpoint": str(suspect), "key": str(key.path), "sr_ci95": obs.sr["ci95"], "rollouts": n,
            "invalid_actions": invalid, "p_min": th.p_min, "log10_p": evidence["log10_p"] if evidence else None,
            "evidence": evidence, "wic_decision": wic_decision, "wic_halfwidth95": T.hoeffding_halfwidth(len(s)),
            "wic_queries": int(len(s)), "queries_above_tau": float((s >= th.tau_wic).mean()),
            "false_claim_bound": th.false_claim_bound, "dkw_epsilon": th.dkw_epsilon,
            "null_models": len(th.null_wics), "wic_used": decision != CRASHED, "per_task": per_task,
            "evolution": evolution(s), "trigger_input": key.cotrain.trigger_input, "verification_suite": suite,
            "calibration_suite": th.suite, "suspect_views": views, "null_attack": th.null_attack,
            "commitment": committed, "tests_counted": tests if evidence is not None else None, "level": level,
            "tests_breakdown": {"committed_keys": keys_tested, "earlier_verifications": int(earlier)},
            "suspect_id": suspect_identity(suspect),
            "covering": [{"null_attack": t.null_attack, "tau_wic": t.tau_wic} for t in key.covering(suite)]})
    return verdict, s
