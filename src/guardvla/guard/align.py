"""Align a suspect's vision features to the reference model's coordinates before the exact test reads them.

A thief can change V's weights without changing what the policy does: permute V's output channels (and the
projector's input columns to match), rotate a ViT's residual stream once its LayerNorm gains are folded, or add
channels the projector ignores. The test's statistic reads V's features in fixed coordinates, so each of these
would move the response to the secret out of the key's subspace S at no cost to the thief. Here the verifier maps
the suspect's features back into the reference model's coordinates first.

The map is fitted on **plain frames only** (the suspect's own benign-mode observations, no frame with the secret,
nothing derived from the imprint key), from V's tokens of the suspect and of the reference model on the same
frames. Under H0 the suspect, the reference and the plain frames are all independent of S, so the fitted map is
too: the aligned response is a vector independent of S and the Beta null law of the share in S stays exact.

The map is as narrow as the symmetry each backbone has, since a wider one costs power (it also "corrects" the
fine-tuning's own drift and turns the response out of S):

- ``identity`` (same width only);
- ``permutation``: an assignment of suspect channels to reference channels (Hungarian on their mean squared
  differences over tokens); it covers the CNN's channel permutations (whole GroupNorm groups and channels inside them) and,
  with a wider suspect, channels added beside V's own (an assignment picks one suspect channel per reference
  channel);
- ``orthogonal`` (ViT backbones, whose residual stream can be rotated once the LayerNorm gains are folded):
  y_ref ~ diag(s) Q y_sus + c with Q orthogonal (Procrustes) and s, c per channel, fitted in turn.

Of the candidates a backbone allows, the narrowest whose fit on the plain tokens is within ``SELECT_FACTOR`` x
the best fit + ``SELECT_SLACK`` is used: an untouched suspect keeps the identity (no cost in power), a permuted
one gets its permutation, a rotated one the rotation. The rule reads plain frames alone, so it keeps the test
exact too; every candidate's fit is recorded.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn as nn

from guardvla.errors import GuardVLAError

KINDS = ("identity", "permutation", "orthogonal")
"""Candidate maps, narrowest first."""
BACKBONE_KINDS = {"cnn": ("identity", "permutation"), "fused-vit": KINDS, "siglip": KINDS}
"""What each vision backbone's symmetries call for (guardvla/models/vision.py): the CNN ends in GroupNorm + GELU,
which admits permutations only; the ViTs end in a residual stream under LayerNorm, which admits rotations."""
SELECT_FACTOR = 1.5
SELECT_SLACK = 0.05
"""A candidate is used when its relative residual is <= SELECT_FACTOR x the best candidate's + SELECT_SLACK (set
before any model was aligned: a fit within half again of the best, or 5% of the reference's variance)."""
MAX_TOKENS = 16384
"""Tokens used for the fit at most (evenly spaced over the plain frames' tokens)."""
ORTHO_ITERS = 20


@dataclass
class Alignment:
    """y_ref = matrix @ y_sus + offset, for V's token features (rows of (..., d_sus))."""

    kind: str
    matrix: np.ndarray
    offset: np.ndarray
    fits: dict[str, float] = field(default_factory=dict)
    """Relative residual of every candidate on the plain tokens (|y_ref - map(y_sus)|^2 / |y_ref - mean|^2)."""
    assignment: list[int] | None = None
    """``permutation``: the suspect channel given to each reference channel."""

    @property
    def identity(self) -> bool:
        return self.kind == "identity"

    def apply(self, features: torch.Tensor) -> torch.Tensor:
        """(B, N, d_sus) -> (B, N, d_ref), in float64."""
        if features.shape[-1] != self.matrix.shape[1]:
            raise GuardVLAError(f"the suspect's vision features have {features.shape[-1]} channels, the alignment "
                                f"was fitted on {self.matrix.shape[1]}")
        if self.identity:
            return features.double()
        m = torch.from_numpy(self.matrix).to(features.device)
        return features.double() @ m.T + torch.from_numpy(self.offset).to(features.device)

    def module(self) -> nn.Module:
        """The map as a float32 layer (P_t reads the suspect's features through it in trigger mode)."""
        d_ref, d_sus = self.matrix.shape
        lin = nn.Linear(d_sus, d_ref)
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(self.matrix).float())
            lin.bias.copy_(torch.from_numpy(self.offset).float())
        lin.requires_grad_(False)
        return lin

    def record(self) -> dict[str, Any]:
        moved = None if self.assignment is None else int(sum(i != j for i, j in enumerate(self.assignment)))
        return {"kind": self.kind, "fits": {k: round(v, 6) for k, v in self.fits.items()},
                "suspect_dim": int(self.matrix.shape[1]), "reference_dim": int(self.matrix.shape[0]),
                "channels_moved": moved}


def _tokens(features: torch.Tensor) -> np.ndarray:
    x = features.detach().double().reshape(-1, features.shape[-1]).cpu().numpy()
    if len(x) > MAX_TOKENS:
        x = x[np.linspace(0, len(x) - 1, MAX_TOKENS).round().astype(int)]
    return x


def _residual(ref: np.ndarray, mapped: np.ndarray) -> float:
    var = float(((ref - ref.mean(0)) ** 2).sum())
    return float(((ref - mapped) ** 2).sum()) / max(var, 1e-20)


def _distances(ref: np.ndarray, sus: np.ndarray) -> np.ndarray:
    """(d_ref, d_sus) mean squared differences between channels over the token rows (not correlations: a channel
    the thief added as a rescaled or shifted copy of a real one correlates with it as well as the real one does,
    but it does not take the real one's values)."""
    return ((ref**2).mean(0)[:, None] + (sus**2).mean(0)[None, :] - 2 * (ref.T @ sus) / len(ref))


def fit_permutation(ref: np.ndarray, sus: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """The 0/1 matrix (d_ref, d_sus) giving each reference channel its own suspect channel, with the smallest total
    squared difference (d_sus >= d_ref)."""
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(_distances(ref, sus))
    order = np.empty(ref.shape[1], dtype=int)
    order[rows] = cols
    m = np.zeros((ref.shape[1], sus.shape[1]))
    m[np.arange(ref.shape[1]), order] = 1.0
    return m, order.tolist()


def fit_orthogonal(ref: np.ndarray, sus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """y_ref ~ diag(s) Q y_sus + c: Q (d_ref, d_sus) with orthonormal rows (Procrustes), s and c per reference
    channel, fitted in turn from s = std(ref) / std(sus-in-Q)."""
    rc = ref - ref.mean(0)
    sc = sus - sus.mean(0)
    s = np.ones(ref.shape[1])
    for _ in range(ORTHO_ITERS):
        u, _, vt = np.linalg.svd((rc / s).T @ sc, full_matrices=False)  # (d_ref, d_sus) cross-covariance
        q = u @ vt
        z = sc @ q.T
        s_new = np.maximum((rc * z).sum(0) / np.maximum((z * z).sum(0), 1e-20), 1e-6)
        if np.allclose(s_new, s, rtol=1e-6):
            s = s_new
            break
        s = s_new
    m = s[:, None] * q
    return m, ref.mean(0) - sus.mean(0) @ m.T


def fit_alignment(suspect: torch.Tensor, reference: torch.Tensor, kinds: Sequence[str] = KINDS) -> Alignment:
    """The narrowest of ``kinds`` that maps the suspect's plain-frame tokens (..., d_sus) onto the reference's
    (..., d_ref) about as well as the best of them."""
    ref, sus = _tokens(reference), _tokens(suspect)
    if len(ref) != len(sus):
        raise GuardVLAError(f"alignment needs the same frames of both models ({len(sus)} and {len(ref)} tokens)")
    d_ref, d_sus = ref.shape[1], sus.shape[1]
    if d_sus < d_ref:
        raise GuardVLAError(f"the suspect's vision features have {d_sus} channels, fewer than the reference's {d_ref}: "
                            "no alignment maps them back")
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise GuardVLAError(f"unknown alignment kind(s) {bad} (known: {', '.join(KINDS)})")
    cands: dict[str, Alignment] = {}
    if "identity" in kinds and d_sus == d_ref:
        cands["identity"] = Alignment("identity", np.eye(d_ref), np.zeros(d_ref))
    if "permutation" in kinds:
        m, order = fit_permutation(ref, sus)
        cands["permutation"] = Alignment("permutation", m, np.zeros(d_ref), assignment=order)
    if "orthogonal" in kinds:
        m, c = fit_orthogonal(ref, sus)
        cands["orthogonal"] = Alignment("orthogonal", m, c)
    if not cands:
        raise GuardVLAError(f"no alignment of {list(kinds)} applies to {d_sus} suspect and {d_ref} reference channels")
    fits = {k: _residual(ref, sus @ a.matrix.T + a.offset) for k, a in cands.items()}
    best = min(fits.values())
    kind = next(k for k in KINDS if k in cands and fits[k] <= SELECT_FACTOR * best + SELECT_SLACK)
    chosen = cands[kind]
    if kind == "permutation" and chosen.assignment == list(range(d_ref)) and d_sus == d_ref:
        chosen = Alignment("identity", np.eye(d_ref), np.zeros(d_ref))  # the assignment found nothing to undo
    chosen.fits = fits
    return chosen


def kinds_for(vision: str | None) -> tuple[str, ...]:
    """The candidate maps for a suspect of this backbone (the key's architecture names it); every kind when unknown."""
    return BACKBONE_KINDS.get(vision or "", KINDS)
