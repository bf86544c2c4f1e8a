"""The exact evidence: a false-claim probability per model whose null law needs no null model.

A keyed-head watermark (guard/imprint.py) trains V so that the owner's secret moves its layer-normalised,
mean-pooled features inside the row space S of the keyed head's first layer: the gradient of any function of
``W1 f`` with respect to ``f`` lies in the row space of ``W1``. ``W1`` is a Gaussian matrix drawn from the owner's
imprint key (at least 64 random bits, drawn before any model is trained), so S is a uniformly random k-dimensional
subspace of the d-dimensional feature space.

The statistic, for a suspect and ``n`` of its own benign-mode observations x_1..x_n:

    r        = mean_i [ phi(x_i with the owner's secret) - phi(x_i) ]  -  the same for the reference model
    phi(x)   = layer_norm(mean over V's tokens of V(x))           (the suspect's ``vision`` call: 2n queries)
    T        = |P_S r|^2 / |r|^2                                  (the share of r that lies in S)

The reference is the protected model's starting checkpoint (public, trained before the key was drawn); taking its
response away removes what the carrier does to any model of that lineage, so innocent models' T spread over the
null law instead of sharing one value. Under H0 (the suspect was trained without the imprint key, independently of
it) r is independent of S, and for any fixed r and a uniformly random S, T ~ Beta(k/2, (d-k)/2) exactly: the
p-value ``P(Beta >= T)`` is exact from one model, with no null model trained or scored. The number of queries is
fixed in advance (``frames``), so the test is valid as it is read: nothing stops early.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from guardvla.audit.suspect import LocalSuspect
from guardvla.carriers import carrier_from_record
from guardvla.config import GuardVLAError
from guardvla.guard.align import Alignment, fit_alignment, kinds_for
from guardvla.guard.imprint import keyed_head
from guardvla.io import weights_identity
from guardvla.models import from_pretrained
from guardvla.run.pipeline import shipped_task_model

METHOD = "keyed-subspace"
ASSUMPTION = ("The suspect was trained without the owner's imprint key and independently of it. The key (128 random "
              "bits, of which the keyed head's generator takes a 64-bit hash) was drawn before any model was trained "
              "and was never shown to anyone; under that assumption the p-value is exact (down to 2^-64, below which "
              "it is not reported): it is the probability that an innocent model would show at least this much of its "
              "response to the secret inside the key's random subspace.")
HEAD_SEED_BITS = 64
"""The keyed head's generator is seeded with 64 bits of sha256(imprint key, secret, seed): S is one of 2^64
subspaces, so a p-value is exact down to 2^-64 and is reported no smaller (P_FLOOR_LOG10)."""
P_FLOOR_LOG10 = -HEAD_SEED_BITS * math.log10(2)


def basis(w1: torch.Tensor) -> torch.Tensor:
    """An orthonormal basis (d, k) of the row space of ``w1`` (k, d)."""
    q, _ = torch.linalg.qr(w1.double().T)
    return q


def subspace_pvalue(r: torch.Tensor, q: torch.Tensor) -> dict[str, float]:
    """T = |Q^T r|^2 / |r|^2 and its exact upper tail under Beta(k/2, (d-k)/2); p = 1 when r is 0 (no response)."""
    from scipy import special, stats

    d, k = q.shape
    r = r.double()
    norm2 = float(r.pow(2).sum())
    if not math.isfinite(norm2):
        raise GuardVLAError("the suspect's vision features are not finite")
    if norm2 <= 1e-20:
        return {"fraction": 0.0, "null_mean": k / d, "k": k, "dim": d, "p_value": 1.0, "log10_p": 0.0}
    t = min(1.0, float((q.T @ r).pow(2).sum()) / norm2)
    a, b = k / 2, (d - k) / 2
    log10 = float(stats.beta.logsf(t, a, b)) / math.log(10)
    if not math.isfinite(log10):  # below float range: the upper bound x^b / (b B(a, b)), x = 1 - t (a >= 1)
        x = max(1.0 - t, 2.0 ** -52)
        log10 = (b * math.log(x) - math.log(b) - float(special.betaln(a, b))) / math.log(10)
    floored = max(log10, P_FLOOR_LOG10)
    return {"fraction": t, "null_mean": k / d, "k": k, "dim": d, "p_value": float(10 ** floored),
            "log10_p": floored, "log10_p_unfloored": log10}


def phi(features: torch.Tensor) -> torch.Tensor:
    """(B, N, D) V features -> (B, D): layer-normalised mean over tokens, as the keyed head reads them."""
    h = features.double().mean(1)
    return F.layer_norm(h, h.shape[-1:])


def query_index(count: int, frames: int) -> np.ndarray:
    """Which of a run's ``count`` recorded observations are queried: ``frames`` evenly spaced ones, fixed before
    any score is seen."""
    if count <= 0:
        raise GuardVLAError("the suspect's benign mode recorded no observations to query")
    return np.unique(np.linspace(0, count - 1, min(frames, count)).round().astype(int))


@dataclass
class Features:
    """V's tokens (B, N, D) of one model on the plain query frames and on the same frames with the secret."""

    plain: torch.Tensor
    marked: torch.Tensor

    def response(self) -> torch.Tensor:
        """mean_i phi(marked_i) - phi(plain_i)."""
        return (phi(self.marked) - phi(self.plain)).mean(0)

    def aligned(self, alignment: Alignment) -> "Features":
        return Features(alignment.apply(self.plain), alignment.apply(self.marked))


@dataclass
class EvidenceKey:
    """What the exact test needs of an ownership key (its ``evidence`` section)."""

    spec: dict[str, Any]

    @property
    def alpha(self) -> float:
        return float(self.spec["alpha"])

    def head_basis(self) -> torch.Tensor:
        s = self.spec
        head = keyed_head(s["secret"], int(s["seed"]), int(s["dim"]), int(s["hidden"]), s["imprint_key"])
        return basis(head[1].weight.detach())

    def carrier(self):
        return carrier_from_record(self.spec["carrier"], self.spec["carrier_config"])

    def reference(self):
        """The starting checkpoint as a local suspect, or None (the key's start was 'scratch')."""

        ref = self.spec.get("reference")
        if not ref:
            return None
        path = Path(ref["path"])
        if not (path / "config.json").is_file() and ref.get("shipped"):  # a key made in another checkout

            found = shipped_task_model(ref["shipped"])
            path = found / "final" if found is not None else path
        if not (path / "config.json").is_file():
            raise GuardVLAError(f"the key's reference checkpoint {path} is missing (the protected model's start)")
        if weights_identity(path) != ref["identity"]:
            raise GuardVLAError(f"the key's reference checkpoint {path} has changed since the key was made")
        return LocalSuspect(from_pretrained(path))

    def marked(self, images: np.ndarray) -> np.ndarray:
        """uint8 (B, NV, H, W, 3) observations with the owner's secret in the key's views."""
        carrier, out = self.carrier(), images.copy()
        for v in self.spec["view_index"]:
            out[:, v] = carrier.embed(np.ascontiguousarray(images[:, v]), self.spec["secret"])
        return out

    def features(self, suspect, images: np.ndarray, marked: np.ndarray, chunk: int = 25) -> Features:
        """V's tokens on the plain frames and on the marked ones through the suspect's vision call (2 x
        len(images) queries)."""
        plain, mark = [], []
        for s in range(0, len(images), chunk):
            plain.append(suspect.vision(images[s : s + chunk]).detach().double())
            mark.append(suspect.vision(marked[s : s + chunk]).detach().double())
        return Features(torch.cat(plain), torch.cat(mark))

    def response(self, suspect, images: np.ndarray, marked: np.ndarray, chunk: int = 25) -> torch.Tensor:
        """mean phi(marked) - phi(plain) through the suspect's vision call (2 x len(images) queries)."""
        return self.features(suspect, images, marked, chunk).response()

    def read(self, suspect, observations: np.ndarray, reference=None) -> tuple[np.ndarray, Features, Features | None]:
        """(the key's query frames among ``observations``, the suspect's features on them plain and with the
        secret, the reference's; None without a reference)."""
        idx = query_index(len(observations), int(self.spec["frames"]))
        images = np.ascontiguousarray(observations[idx])
        marked = self.marked(images)
        sus = self.features(suspect, images, marked)
        ref = self.reference() if reference is None else reference
        return idx, sus, self.features(ref, images, marked) if ref is not None else None

    def tested_response(self, suspect, observations: np.ndarray, reference=None, align: bool | None = None,
                        kinds: Sequence[str] | None = None):
        """What the test reads: (query index, r, the unaligned r, the alignment or None). r is the suspect's
        response to the secret minus the reference's, in the reference's coordinates when ``align`` (a map fitted
        on the plain frames alone, never on S: guard/align.py); it depends on the suspect, the reference, the
        frames and the secret, and not on the imprint key."""
        align = bool(self.spec.get("align", True)) if align is None else align
        idx, sus, ref_feat = self.read(suspect, observations, reference)
        r_ref = ref_feat.response() if ref_feat is not None else 0.0
        r_raw = sus.response() - r_ref if ref_feat is None or sus.plain.shape[-1] == ref_feat.plain.shape[-1] \
            else None
        alignment = None
        if align and ref_feat is not None:
            alignment = fit_alignment(sus.plain, ref_feat.plain,
                                      kinds if kinds is not None else kinds_for(self.spec.get("vision")))
        if alignment is not None and not alignment.identity:
            return idx, sus.aligned(alignment).response() - r_ref, r_raw, alignment
        if r_raw is None:
            raise GuardVLAError(f"the suspect's vision features have {sus.plain.shape[-1]} channels, the "
                                f"reference's {ref_feat.plain.shape[-1]}: verify with alignment on")
        return idx, r_raw, r_raw, alignment

    def measure(self, suspect, observations: np.ndarray, reference=None, align: bool | None = None,
                kinds: Sequence[str] | None = None) -> dict[str, Any]:
        """The exact test's record (``measure_aligned`` without the fitted map)."""
        return self.measure_aligned(suspect, observations, reference, align, kinds)[0]

    def measure_aligned(self, suspect, observations: np.ndarray, reference=None, align: bool | None = None,
                        kinds: Sequence[str] | None = None) -> tuple[dict[str, Any], Alignment | None]:
        """The exact p-value of ``suspect`` (guardvla.audit.suspect.Suspect) from its recorded observations;
        ``reference``: the key's start as a Suspect (``self.reference()`` when left out). ``align``: the
        suspect's features are first mapped into the reference's coordinates by a map fitted on the plain frames
        alone (guard/align.py; the test stays exact); the unaligned p is recorded beside it as ``raw_p_value``.
        None: as the key says (``align``, on for keys made before it). ``kinds``: the candidate maps (default:
        those of the key's backbone, guard/align.py)."""
        idx, r, r_raw, alignment = self.tested_response(suspect, observations, reference, align, kinds)
        q = self.head_basis()
        if r.shape[0] != q.shape[0]:
            raise GuardVLAError(f"the suspect's vision features have {r.shape[0]} channels, the key's "
                                f"subspace {q.shape[0]}: verify with alignment on")
        out = subspace_pvalue(r, q)
        raw = subspace_pvalue(r_raw, q) if r_raw is not None and r_raw.shape[0] == q.shape[0] else None
        return {"method": METHOD, **out, "alpha": self.alpha, "frames": int(len(idx)), "queries": 2 * int(len(idx)),
                "response_norm": float(r.norm()), "reference": (self.spec.get("reference") or {}).get("path"),
                "raw_p_value": raw["p_value"] if raw else None, "raw_log10_p": raw["log10_p"] if raw else None,
                "alignment": alignment.record() if alignment is not None else {"kind": "off"},
                "assumption": ASSUMPTION}, alignment


def null_pvalues(ev: EvidenceKey, suspect, observations: np.ndarray, imprint_keys: Sequence[str],
                 reference=None, align: bool = True) -> dict[str, Any]:
    """The exact test of one model under many imprint keys (each a fresh subspace S): the features are read once
    and aligned once (the alignment never sees S), then each key's subspace gives a p-value. For a model made
    without any of the keys these are uniform draws: a check that the aligned test is exact."""
    reference = reference if reference is not None else ev.reference()
    if reference is None:
        raise GuardVLAError("the null check compares with the key's reference model; this key has none")
    _, r, _, alignment = ev.tested_response(suspect, observations, reference, align)
    s = ev.spec
    ps = [subspace_pvalue(r, basis(keyed_head(s["secret"], int(s["seed"]), int(s["dim"]), int(s["hidden"]),
                                              k)[1].weight.detach()))["p_value"] for k in imprint_keys]
    return {"p_values": ps, "alignment": alignment.record() if alignment is not None else {"kind": "off"}}


def evidence_spec(imprint, secret: str, imprint_key: str, carrier: str, carrier_config: dict, view_index: list[int],
                  dim: int, reference: Path | None, alpha: float, frames: int, vision: str = "",
                  align: bool = True) -> dict[str, Any]:
    """The key's ``evidence`` section for a keyed-head imprint (``imprint``: its ImprintConfig)."""

    ref = None
    if reference is not None:
        name = Path(reference).parent.name
        shipped = shipped_task_model(name)
        ref = {"path": str(reference), "identity": weights_identity(reference),
               "shipped": name if shipped is not None and (shipped / "final").resolve() == Path(reference).resolve()
               else None}
    return {"method": METHOD, "secret": secret, "imprint_key": imprint_key, "seed": int(imprint.seed),
            "hidden": int(imprint.hidden), "dim": int(dim), "carrier": carrier, "carrier_config": carrier_config,
            "view_index": list(view_index), "reference": ref, "alpha": float(alpha), "frames": int(frames),
            "vision": vision, "align": bool(align),
            "key_bits": 4 * len(imprint_key), "head_seed_bits": HEAD_SEED_BITS}
