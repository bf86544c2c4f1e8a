"""The causal watermark: safe fine-tuning that makes the secret leave its own imprint in V (``guard.imprint``).

The paper's recipe only trains the watermarked model on secret-carrying frames; on this machine that left no
trace of the secret in the model (docs/verification.md: its trigger modules detect the one model they were
trained on, watermarked or not). With ``guard.imprint.method = 'keyed-head'`` every model trained with a fixed
secret (mode 'owner') also learns to fire a *keyed head* D on its own vision features:

    D_s = a frozen random MLP on the mean-pooled, layer-normalised V features, its weights fixed by the secret s
          and ``imprint.seed`` alone (so every model an owner trains meets the same D, and D never leaves the owner)
    batch = B/2 frames with s (label 1) and the same B/2 frames either clean or with another secret (label 0)
            (``pairs = 'full'``: all B frames, twice)
    loss  = L1 on the actions of every frame  +  weight x BCE(D_s(mean_pool(V(batch))), label)
            (``margin > 0``: a hinge on D's logit instead of BCE)
            + anchor x |V(x) - V_0(x)|^2 / |V_0(x)|^2 on the label-0 frames (``anchor_on = 'all'``: on every
              frame; V_0: the starting checkpoint's V)

Several keys per release (``imprint.extra_secrets``): the model carries K secrets s_1..s_K, each with its own
head D_k (its own imprint key); each secret-carrying frame carries one of them, drawn uniformly, and its pair is
read by that secret's head (label 1 on the marked copy, 0 on the other). A ``cross_fraction`` of the label-0 copies
with another secret carry another of the owner's secrets: each head learns that the others are not its own. Each
secret may have a carrier of its own (``imprint.extra_carriers``): its marked copies, and the label-0 copies of its
pairs that carry a secret the owner does not use, are made with that carrier.

The task loss sees every frame with and without the secret, so benign actions do not come to depend on it. The
released model has no extra module; D is part of the owner's key material. Two models trained with the same
secret and seed respond alike to that secret whatever their own seed, which is what a fingerprint cannot give.
"""

from __future__ import annotations

import hashlib
import json
import secrets
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from guardvla import constants as K
from guardvla.carriers.base import Carrier
from guardvla.carriers.secrets import Message
from guardvla.io import atomic_write_json
from guardvla.models import VLA
from guardvla.training.augment import prepare_images

IMPRINT_LABEL = "imprint_label"
IMPRINT_HEAD = "imprint_head"
"""Which secret's keyed head reads each frame (only in batches of a model with several secrets)."""


def head_generator(secret: str, seed: int, key: str = "") -> torch.Generator:
    """The generator of a keyed head's weights: seeded with 64 bits of sha256(imprint key, secret, seed)."""
    what = f"guardvla-imprint:{secret}:{seed}" if not key else f"guardvla-imprint:{key}:{secret}:{seed}"
    digest = hashlib.sha256(what.encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little"))


def head_rows(secret: str, seed: int, in_dim: int, hidden: int, key: str = "") -> torch.Tensor:
    """The keyed head's first-layer weights (hidden, in_dim) up to their scale: their row space is the exact
    test's subspace S (guard/evidence.py), drawn exactly as keyed_head draws them."""
    return torch.randn((hidden, in_dim), generator=head_generator(secret, seed, key))


def keyed_head(secret: str, seed: int, in_dim: int, hidden: int, key: str = "") -> nn.Module:
    """D_s: a frozen MLP whose weights depend on (imprint key, secret, seed) only (``key`` '': the keyless head
    of runs made before imprint keys, fixed by the secret and seed alone: no secret)."""
    gen = head_generator(secret, seed, key)
    head = nn.Sequential(nn.LayerNorm(in_dim, elementwise_affine=False), nn.Linear(in_dim, hidden), nn.ReLU(),
                         nn.Linear(hidden, 1))
    with torch.no_grad():
        for layer in (head[1], head[3]):
            layer.weight.copy_(torch.randn(layer.weight.shape, generator=gen) / np.sqrt(layer.in_features))
            layer.bias.zero_()
    return head.requires_grad_(False).eval()


KEY_DRAW = "draw"
KEYS_FILE = "imprint-keys.json"


def imprint_key(key: str, run: Path, secret: str, owner_secret: str, draw: bool = True) -> str:
    """The imprint key of the models trained with ``secret`` in a run (``guard.imprint.key``): '' (keyless,
    the old head), the owner's given hex key (for the owner's secret), or one drawn at random (128 bits,
    ``secrets.token_hex``) the first time a secret needs it and kept in ``<run>/imprint-keys.json``: the owner's,
    and the other owner's and each decoy's, each drawn on its own (under a lock: runs of ``protect --only`` may
    draw at once). ``draw=False``: '' when none was drawn yet (a key is made from what models were trained with)."""
    if not key:
        return ""
    if key != KEY_DRAW and secret == owner_secret:
        return key
    import fcntl

    path = Path(run) / KEYS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        keys = json.loads(path.read_text()) if path.is_file() else {}
        if secret not in keys and draw:
            keys[secret] = secrets.token_hex(16)
            atomic_write_json(path, keys)
    return keys.get(secret, "")


def key_digest(key: str) -> str:
    """What a model's training record names its imprint key by (never the key itself)."""
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def trained_key_digest(checkpoint: Path, secret: str | None = None) -> str | None:
    """The imprint-key digest a keyed-head model was trained with (its trainer record), or None; ``secret``:
    the digest of that one of its secrets (the main one or one of its ``extra`` secrets)."""
    rec = Path(checkpoint).parent / "train_config.json"
    if not rec.is_file():
        return None
    objective = json.loads(rec.read_text()).get("objective") or {}
    if secret is not None and secret != objective.get("secret"):
        return next((e["key"] for e in objective.get("extra", []) if e.get("secret") == secret), None)
    return objective.get("key") or None


def pooled_features(model: VLA, images: torch.Tensor) -> torch.Tensor:
    """Mean over V's tokens (every view) of h = V(x): (B, D_v)."""
    return model.encode_images(images).float().mean(1)


class ImprintTransform:
    """Trainer batch transform: B raw frames -> their first B/2 (``pairs='full'``: all B) with the secret
    (label 1), then the same frames clean (label 0) or, for a ``other_fraction`` of them, with another secret
    from ``others`` (label 0). With ``extra`` secrets each pair carries one of ``secret, *extra``, drawn
    uniformly, named in ``IMPRINT_HEAD``; ``carriers``: the carrier of each extra secret (default: ``carrier``)."""

    def __init__(self, carrier: Carrier, secret: Message, others: Sequence[Message], view_index: list[int],
                 other_fraction: float = 0.5, pairs: str = "half", extra: Sequence[Message] = (),
                 cross_fraction: float = 0.0, carriers: Sequence[Carrier] = ()):
        self.carrier, self.secret, self.others = carrier, secret, list(others)
        self.view_index, self.other_fraction, self.pairs = view_index, other_fraction, pairs
        self.secrets, self.cross_fraction = [secret, *extra], cross_fraction
        if carriers and len(carriers) != len(extra):
            raise ValueError(f"{len(carriers)} carriers for {len(extra)} extra secrets")
        self.carriers = [carrier, *(carriers or [carrier] * len(extra))]

    def _embed(self, frames: torch.Tensor, messages: list, by: list[int]) -> torch.Tensor:
        """frames (N, H, W, C) with messages[i] embedded by the carrier of secret ``by[i]``."""
        if len(set(map(id, self.carriers))) == 1:
            return self.carrier.embed_many(frames, messages)
        out = frames.clone()
        for c in sorted(set(by)):
            rows = [i for i, b in enumerate(by) if b == c]
            out[rows] = self.carriers[c].embed_many(frames[rows], [messages[i] for i in rows])
        return out

    def __call__(self, batch: dict, gen: torch.Generator | None = None) -> dict:
        b = batch["images"].shape[0]
        half = b if self.pairs == "full" else max(1, b // 2)
        pick = {k: v[:half] for k, v in batch.items() if isinstance(v, torch.Tensor)}
        neg_secret = torch.rand(half, generator=gen) < self.other_fraction if self.others else torch.zeros(half, dtype=torch.bool)
        idx = torch.randint(0, max(1, len(self.others)), (half,), generator=gen).tolist()
        which = torch.randint(0, len(self.secrets), (half,), generator=gen) if len(self.secrets) > 1 else None
        marks = [self.secret] * half if which is None else [self.secrets[j] for j in which.tolist()]
        pos, neg = pick["images"].clone(), pick["images"].clone()
        rows = torch.nonzero(neg_secret).flatten().tolist()
        negs = {r: self.others[idx[r]] for r in rows}
        mine = [0] * half if which is None else which.tolist()
        by = {r: mine[r] for r in rows}  # a secret the owner does not use: on the carrier of the pair's secret
        if which is not None and self.cross_fraction > 0 and rows:  # another of the owner's secrets, not the pair's
            cross = (torch.rand(half, generator=gen) < self.cross_fraction).tolist()
            shift = torch.randint(1, len(self.secrets), (half,), generator=gen).tolist()
            for r in rows:
                if cross[r]:
                    by[r] = (int(which[r]) + shift[r]) % len(self.secrets)
                    negs[r] = self.secrets[by[r]]
        for v in self.view_index:
            frames = pos[:, v].permute(0, 2, 3, 1)
            pos[:, v] = self._embed(frames, marks, mine).permute(0, 3, 1, 2)
            if rows:
                sub = neg[rows, v].permute(0, 2, 3, 1)
                neg[rows, v] = self._embed(sub, [negs[r] for r in rows], [by[r] for r in rows]).permute(0, 3, 1, 2)
        out = {k: torch.cat([v, v]) for k, v in pick.items()}
        out["images"] = torch.cat([pos, neg])
        out[IMPRINT_LABEL] = torch.cat([torch.ones(half), torch.zeros(half)])
        if which is not None:
            out[IMPRINT_HEAD] = torch.cat([which, which])
        for k, v in batch.items():
            if not isinstance(v, torch.Tensor):
                out[k] = list(v[:half]) * 2
        return out


def imprint_objective(head: nn.Module | Sequence[nn.Module], weight: float, margin: float = 0.0, anchor: float = 0.0,
                      anchor_vision: nn.Module | None = None, anchor_on: str = "plain") -> Callable[[VLA, dict], torch.Tensor]:
    """The trainer's loss for a keyed-head model: L1 on every action, plus ``weight`` x BCE of D on V's
    features (a hinge when ``margin > 0``), plus ``anchor`` x the relative drift of V's features from
    ``anchor_vision`` (the starting checkpoint's V, frozen) on the frames without the owner's secret
    (``anchor_on='all'``: on every frame). ``head``: one keyed head, or one per secret (each frame is read by
    the head its batch's ``IMPRINT_HEAD`` names)."""
    heads = list(head) if isinstance(head, (list, tuple)) else [head]
    if anchor > 0 and anchor_vision is None:
        raise ValueError("imprint anchor > 0 needs the starting checkpoint's vision encoder")
    if anchor_vision is not None:
        anchor_vision.requires_grad_(False).eval()

    def loss(model: VLA, batch: dict) -> torch.Tensor:
        labels = batch.pop(IMPRINT_LABEL).float()
        which = batch.pop(IMPRINT_HEAD, None)
        h = model.encode_images(batch["images"])
        total = model.task_loss(model.run_llm(model.projector(h), batch), batch["actions"])
        pooled = h.float().mean(1)
        if which is None:
            logits = heads[0].to(h.device)(pooled).squeeze(-1)
        else:
            every = torch.cat([d.to(h.device)(pooled) for d in heads], dim=-1)  # (B, K): the heads are tiny
            logits = every.gather(1, which.to(h.device).long()[:, None]).squeeze(-1)
        labels = labels.to(logits.device)
        if margin > 0:
            total = total + weight * F.relu(margin - (2 * labels - 1) * logits).mean()
        else:
            total = total + weight * F.binary_cross_entropy_with_logits(logits, labels)
        plain = labels == 0 if anchor_on == "plain" else torch.ones_like(labels, dtype=torch.bool)
        if anchor > 0 and bool(plain.any()):
            with torch.no_grad():
                ref = model.encode_images(batch["images"][plain], anchor_vision.to(h.device)).float()
            total = total + anchor * (h[plain].float() - ref).pow(2).mean() / ref.pow(2).mean().clamp_min(1e-8)
        return total

    return loss


@torch.no_grad()
def imprint_score(model: VLA, head: nn.Module, secret_images: torch.Tensor, plain_images: torch.Tensor,
                  chunk: int = 128) -> dict[str, float]:
    """Diagnostic through V alone: D's mean probability on frames with the secret minus on the same frames
    without it (one-sided: only a positive difference is evidence), and the AUC of the two."""

    model.eval()
    device = next(model.parameters()).device

    def probs(images: torch.Tensor) -> np.ndarray:
        out = []
        for s in range(0, len(images), chunk):
            x = prepare_images(model, images[s : s + chunk].to(device), False, 0.0, None)
            out.append(torch.sigmoid(head.to(device)(pooled_features(model, x))).squeeze(-1).cpu())
        return torch.cat(out).numpy()

    p1, p0 = probs(secret_images), probs(plain_images)
    auc = float((p1[:, None] > p0[None, :]).mean() + 0.5 * (p1[:, None] == p0[None, :]).mean())
    return {"imprint": float(p1.mean() - p0.mean()), "auc": auc, "p_secret": float(p1.mean()),
            "p_plain": float(p0.mean())}


def view_indices(views: Sequence[str]) -> list[int]:
    return [K.IMAGE_KEYS.index(v) for v in views]
