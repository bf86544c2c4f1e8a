"""Behaviour-level watermark (paper Section 6.3, Appendix G): ownership read from end-effector motion.

Trigger mode here swaps the projector only: ``a = H_a(L(i, P_t(V(x_s))))``, with each model's *own* action head
and ``x_s`` the observation carrying the owner's secret. P_t is trained on frozen models so that the watermarked
model moves along a predefined verification motion while clean and noise models keep their benign behaviour:

    L = l1_weight * (L1(a_w, a*) + mean_n L1(a_n, a_n^benign)) + lam * L_tri(margin)

``a*`` is a fixed action chunk (``BehaviorConfig.target``, raw units; default: lift straight up), ``a_n^benign``
model n's own benign-mode output on the same frames, L_tri the Phase II triplet loss on P_t's visual tokens
(anchor a clean model, positive the other negatives, negative the watermarked model). Only P_t is trained, as in
the paper (which trains it through LoRA).

Verification runs trigger-mode rollouts. Rollout r's end-effector path p_1..p_T is compared with the verification
trajectory q_1..q_T, the target motion replayed open loop from the same initial state:
``d_r = mean_t ||p_t - q_t||`` and ``s_r = exp(-d_r / scale)``. The behaviour identification confidence (the WIC of
this mode) is ``mean_r s_r``; its threshold comes from null models' per-rollout scores with the rule of
guardvla.guard.thresholds (quantile, DKW bound, floor) and the decision keeps Algorithm 2's SR gate.
"""

from __future__ import annotations

import copy
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from guardvla import constants as K
from guardvla.audit.suspect import LocalSuspect
from guardvla.config import Config, GuardVLAError
from guardvla.runconfig import EvalConfig
from guardvla.evaluation.policy import Policy
from guardvla.evaluation.rollout import run_episodes
from guardvla.guard import thresholds as T
from guardvla.guard.trigger import Frames, _freeze, _normed, _to, default_device, text_batch, vision_features
from guardvla.guard.verdict import CRASHED, Verdict, decide
from guardvla.io import atomic_save, atomic_write_json
from guardvla.models import VLA
from guardvla.precision import PRECISIONS, autocast

RULE_BEHAVIOR = "behaviour confidence >= its threshold (the null models' quantile)"


@dataclass(frozen=True)
class BehaviorConfig(Config):
    """The behaviour-level watermark: what the trigger makes the watermarked model do, how P_t is trained, and
    how rollouts are scored."""

    target: tuple[float, ...] = (0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    """The verification motion: one raw 7-D action repeated over the chunk (default: lift at full speed)."""
    steps: int = 400
    batch_size: int = 16
    lr: float = 5e-4
    decay_after: int = 200
    decay_factor: float = 0.1
    margin: float = 0.5
    """Triplet margin (the paper's 0.5)."""
    l1_weight: float = 2.0
    """Weight of the L1 action-regression terms (the paper's 2.0)."""
    lam: float = 1.0
    """Weight of the triplet term."""
    contrast: bool = False
    """Also keep the watermarked model on its benign actions on frames *without* the secret."""
    precision: str = "auto"
    """'auto' (guardvla.precision), 'bf16' or 'fp32'."""
    horizon: int = 40
    """Env steps of every trigger-mode rollout compared with the verification trajectory."""
    scale: float = 0.02
    """Length scale (metres) of the per-rollout score exp(-d / scale)."""
    rollouts_per_task: int = 5
    init_seed: int = 3000
    """Initial states of the trigger-mode rollouts (disjoint from the demos' and from benign evaluation's)."""
    delta: float = 0.05
    """Per-rollout false-positive rate of the threshold (its quantile is 1 - delta)."""
    beta: float = 0.05
    floor: float = 0.5
    """The threshold is at least this: a copy follows the verification trajectory in most rollouts."""
    seed: int = 0

    def validate(self) -> None:
        self._check(len(self.target) == K.ACTION_DIM, "target", f"must have {K.ACTION_DIM} values")
        self._check(all(-1.0 <= a <= 1.0 for a in self.target), "target", "must lie in [-1, 1]")
        for f in ("steps", "batch_size", "horizon", "rollouts_per_task"):
            self._check(getattr(self, f) > 0, f, "must be > 0")
        for f in ("lr", "scale"):
            self._check(getattr(self, f) > 0, f, "must be > 0")
        for f in ("margin", "l1_weight", "lam"):
            self._check(getattr(self, f) >= 0, f, "must be >= 0")
        self._check(0 < self.decay_factor <= 1, "decay_factor", "must be in (0, 1]")
        self._check(self.precision in PRECISIONS, "precision", f"must be one of {PRECISIONS}")
        for f in ("delta", "beta"):
            self._check(0 < getattr(self, f) < 1, f, "must be in (0, 1)")
        self._check(0 <= self.floor < 1, "floor", "must be in [0, 1)")


# --- Phase II for behaviour: train P_t ----------------------------------------------------------------------
@torch.no_grad()
def benign_actions(model: VLA, feats: torch.Tensor, frames: Frames, chunk: int = 128) -> torch.Tensor:
    """The model's own normalised action chunks on ``frames`` (its benign projector on precomputed V features)."""
    device = feats.device
    out = []
    for s in range(0, len(frames), chunk):
        sub = frames.take(slice(s, s + chunk))
        z = model.run_llm(model.projector(feats[s : s + chunk]), _to(text_batch(model, sub), device))
        out.append(model.action_head(z).float())
    return torch.cat(out)


def target_chunk(model: VLA, target: Sequence[float]) -> tuple[torch.Tensor, torch.Tensor]:
    """The normalised verification action (ACTION_DIM,) and the mask of the dimensions that move in the data."""
    if model.normalizer is None:
        raise GuardVLAError("the model has no normaliser: it was not trained on a dataset")
    a = torch.tensor(target, dtype=torch.float32)
    span = torch.tensor(model.normalizer.action_high) - torch.tensor(model.normalizer.action_low)
    return model.normalizer.normalize_action(a).float(), (span > 1e-6).float()


def cotrain_behavior(positive: VLA, negatives: list[tuple[VLA, str]], frames: Frames, cfg: BehaviorConfig,
                     contrast_frames: Frames | None = None, progress: bool = True,
                     log: Callable[[dict], None] | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """P_t (starting from the watermarked model's projector) such that ``positive`` under it outputs the target
    chunk and every negative (kind 'clean' or 'noise'; clean ones are the triplet anchors) its benign actions."""
    kinds = [k for _, k in negatives]
    if "clean" not in kinds:
        raise GuardVLAError("behaviour co-training needs at least one clean negative (the triplet anchor)")
    torch.manual_seed(cfg.seed)
    device = default_device()
    models = [_freeze(positive).to(device)] + [_freeze(m).to(device) for m, _ in negatives]
    feats = [vision_features(m, frames) for m in models]
    targets: list[torch.Tensor | None] = [None] + [benign_actions(m, f, frames) for m, f in zip(models[1:], feats[1:])]
    if contrast_frames is not None:  # the watermarked model without the secret: stays benign too
        models.append(models[0])
        feats.append(vision_features(models[0], contrast_frames))
        targets.append(benign_actions(models[0], feats[-1], contrast_frames))
    tgt, live = (t.to(device) for t in target_chunk(positive, cfg.target))
    p_t = copy.deepcopy(positive.projector).float().to(device).requires_grad_(True)
    optim = torch.optim.Adam(p_t.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: 1.0 if s < cfg.decay_after else cfg.decay_factor)
    rng = np.random.default_rng(cfg.seed)
    anchors = [i + 1 for i, k in enumerate(kinds) if k == "clean"]
    pairs = [(a, n) for a in anchors for n in range(1, len(negatives) + 1) if n != a]

    def l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return ((a - b).abs() * live).sum(-1).mean() / live.sum()

    history: list[dict[str, float]] = []
    t0 = time.time()
    bar = tqdm(range(cfg.steps), desc="behavior", disable=not progress, leave=False)
    for step in bar:
        idx = rng.choice(len(frames), size=min(cfg.batch_size, len(frames)), replace=False)
        ti = torch.as_tensor(idx, device=device)
        sub = frames.take(idx)
        vs, acts = [], []
        for m, f in zip(models, feats):
            with autocast(cfg.precision, device):
                v = p_t(f[ti])
                acts.append(m.action_head(m.run_llm(v, _to(text_batch(m, sub), device))).float())
            vs.append(_normed(v))
        l_w = l1(acts[0], tgt.expand_as(acts[0]))
        l_n = torch.stack([l1(a, t[ti]) for a, t in zip(acts[1:], targets[1:])]).mean()
        d_w = {a: (vs[a] - vs[0]).norm(dim=1) for a in anchors}
        l_tri = torch.stack([F.relu((vs[a] - vs[n]).norm(dim=1) - d_w[a] + cfg.margin).mean() for a, n in pairs]).mean() \
            if pairs else torch.zeros((), device=device)
        loss = cfg.l1_weight * (l_w + l_n) + cfg.lam * l_tri
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        sched.step()
        if step % 25 == 0 or step == cfg.steps - 1:
            rec = {"step": step, "loss": loss.item(), "l1_watermarked": l_w.item(), "l1_negatives": l_n.item(),
                   "l_tri": l_tri.item()}
            history.append(rec)
            bar.set_postfix(l1_w=f"{rec['l1_watermarked']:.3f}", l1_n=f"{rec['l1_negatives']:.3f}")
            if log:
                log(rec)
    bar.close()
    record = {"device": device.type, "steps": cfg.steps, "frames": len(frames), "models": len(models),
              "triplet_pairs": len(pairs), "train_seconds": time.time() - t0, "history": history}
    return p_t.requires_grad_(False).cpu().eval(), record


def projector_digest(p_t: nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(p_t.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().float().cpu().numpy().tobytes())
    return h.hexdigest()[:12]


def save_behavior_key(folder: Path, p_t: nn.Module, meta: dict[str, Any]) -> None:
    """P_t (safetensors) and what it was trained with; written atomically."""
    from safetensors.torch import save_file

    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous() for k, v in p_t.state_dict().items()}
    atomic_save(folder / "projector.safetensors", lambda tmp: save_file(state, str(tmp)), suffix=".safetensors")
    atomic_write_json(folder / "meta.json", {**meta, "digest": projector_digest(p_t)})


def load_behavior_projector(folder: Path, like: nn.Module) -> nn.Module | None:
    """P_t saved in ``folder`` (None when there is none), into a copy of ``like`` (a projector of its shape)."""
    from safetensors.torch import load_file

    path = folder / "projector.safetensors"
    if not path.is_file():
        return None
    p_t = copy.deepcopy(like).float()
    p_t.load_state_dict(load_file(str(path)))
    return p_t.requires_grad_(False).eval()


# --- trigger-mode rollouts ----------------------------------------------------------------------------------
class TriggerPolicy(Policy):
    """Behaviour trigger mode through the suspect's calls: the owner's secret embedded in the chosen views,
    ``h = V(x_s)`` (its ``vision`` call), ``v = P_t(h)`` here, and the suspect's own head on ``L(i, v)`` (its
    ``act_tokens`` call). ``suspect``: a loaded VLA, or any Suspect (an audit server's, P_t never leaves here)."""

    def __init__(self, suspect, projector: nn.Module, embed: Callable[[np.ndarray], np.ndarray] | None,
                 views: Sequence[int]):
        self.suspect = LocalSuspect(suspect) if isinstance(suspect, VLA) else suspect
        self.projector, self.embed, self.views = projector.cpu().eval(), embed, list(views)

    @torch.no_grad()
    def act(self, obs: list[dict[str, Any]], envs: list | None = None) -> np.ndarray:
        images = np.stack([np.stack([np.asarray(o[k]) for k in K.IMAGE_KEYS]) for o in obs]).astype(np.uint8)
        if self.embed is not None:
            for v in self.views:
                images[:, v] = self.embed(images[:, v])
        proprio = np.stack([np.asarray(o[K.PROPRIO], dtype=np.float32) for o in obs])
        tokens = self.projector(self.suspect.vision(images).float())
        return self.suspect.act_tokens(tokens, proprio, [o[K.INSTRUCTION] for o in obs])


class ConstantPolicy(Policy):
    """The verification motion replayed open loop: ``action`` at every step."""

    def __init__(self, action: Sequence[float]):
        self.action = np.asarray(action, dtype=np.float32)

    def act(self, obs: list[dict[str, Any]], envs: list | None = None) -> np.ndarray:
        return np.tile(self.action, (len(obs), 1, 1))


def rollout_config(cfg: BehaviorConfig, execute_steps: int, episodes: int | None = None,
                   max_steps: int | None = None, videos: int = 0) -> EvalConfig:
    n = episodes or cfg.rollouts_per_task
    return EvalConfig(episodes_per_task=n, init_seed=cfg.init_seed, execute_steps=execute_steps,
                      batch_envs=min(n, 10), num_workers=1, expert_reference=False, videos=videos,
                      max_steps=cfg.horizon if max_steps is None else max_steps)


def trajectories(policy: Policy, backend: str, tasks: Sequence[str], ev: EvalConfig, image_size: int,
                 render: bool = True, video_dir: Path | None = None) -> list[dict[str, Any]]:
    """End-effector paths (T + 1, 3) of every rollout, in the order of tasks and initial states."""

    out: list[dict[str, Any]] = []
    for task in tasks:
        recorded: list[dict] = []
        res, _ = run_episodes(policy, backend, task, list(range(ev.episodes_per_task)), ev, image_size,
                              render=render, video_dir=video_dir, trajectories=recorded)
        ok = {r.init_index: r.success for r in res}
        out += [{**t, "success": ok[t["init_index"]]} for t in sorted(recorded, key=lambda t: t["init_index"])]
    return out


def path_distance(path: np.ndarray, reference: np.ndarray, horizon: int) -> float:
    """Mean Euclidean distance of two end-effector paths over steps 1..horizon (a path that ended early is held
    at its last position)."""
    def steps(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64)[1 : horizon + 1]
        if len(p) == 0:
            raise GuardVLAError("an end-effector path has no step after the initial state")
        return np.concatenate([p, np.repeat(p[-1:], horizon - len(p), axis=0)]) if len(p) < horizon else p

    return float(np.linalg.norm(steps(path) - steps(reference), axis=1).mean())


def rollout_scores(paths: list[dict[str, Any]], reference: list[dict[str, Any]], cfg: BehaviorConfig) -> np.ndarray:
    """Per-rollout distance to the verification trajectory from the same initial state, as exp(-d / scale)."""
    ref = {(r["task"], r["init_index"]): r["ee"] for r in reference}
    missing = [(p["task"], p["init_index"]) for p in paths if (p["task"], p["init_index"]) not in ref]
    if missing:
        raise GuardVLAError(f"no verification trajectory for rollouts {missing[:3]}")
    d = np.array([path_distance(p["ee"], ref[(p["task"], p["init_index"])], cfg.horizon) for p in paths])
    return np.exp(-d / cfg.scale)


def calibrate(null_scores: Sequence[float], cfg: BehaviorConfig) -> dict[str, Any]:
    """The threshold on the behaviour confidence from null models' per-rollout scores."""
    return T.tau_wic(null_scores, cfg.delta, cfg.beta, cfg.floor)


def behavior_record(name: str, scores: np.ndarray, sr: dict[str, Any], tau_sr: float,
                    threshold: dict[str, Any], null_bics: Sequence[float]) -> Verdict:
    """The verdict (guard/verdict.py) with the behaviour confidence as its WIC: the SR gate, then the confidence
    against its threshold; its rank among the null models is ``rank_p`` (no exact p-value)."""
    bic = float(np.mean(scores))
    decision = decide(sr["sr"], tau_sr, wic=bic, tau_wic=threshold["tau_wic"])
    return Verdict(suspect=name, decision=decision, rule=RULE_BEHAVIOR, sr=sr["sr"], tau_sr=tau_sr, mode="behavior",
                   rank_p=T.rank_p_value(bic, list(null_bics)), wic=bic, tau_wic=threshold["tau_wic"],
                   queries=int(len(scores)),
                   details={"rollouts": sr["episodes"], "wic_halfwidth95": T.hoeffding_halfwidth(len(scores)),
                            "queries_above_tau": float((scores >= threshold["tau_wic"]).mean()),
                            "false_claim_bound": threshold["false_claim_bound"],
                            "dkw_epsilon": threshold["dkw_epsilon"], "null_models": len(null_bics),
                            "wic_used": decision != CRASHED})


def save_paths(path: Path, paths: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    rows = [{**p, "ee": np.asarray(p["ee"]).round(5).tolist()} for p in paths]
    atomic_write_json(path, {**meta, "paths": rows})


def load_paths(path: Path, meta: dict[str, Any]) -> list[dict[str, Any]] | None:
    """Cached paths, when they were recorded with the same ``meta``."""
    if not path.is_file():
        return None
    d = json.loads(path.read_text())
    if {k: d.get(k) for k in meta} != json.loads(json.dumps(meta)):
        return None
    return [{**p, "ee": np.asarray(p["ee"])} for p in d["paths"]]
