"""The decision thresholds and what they guarantee (the paper's Appendix B), plus model-level p-values.

- tau_sr = p_min + sqrt(ln(1 / delta_sr) / (2 n)): a model whose true success rate is at most p_min passes the
  benign gate with probability at most delta_sr (one-sided Hoeffding).
- tau_wic = the (1 - delta_wic) empirical quantile of N0 pooled per-query scores of reference (null) models; with
  probability 1 - beta an unwatermarked model's per-query score exceeds it with probability at most
  delta_wic + eps, eps = sqrt(ln(2 / beta) / (2 N0)) (Dvoretzky-Kiefer-Wolfowitz). The bound treats queries as
  independent draws; queries of one model are correlated, so the model-level p-value is reported beside it.
  An optional floor (``guard.calibrate.wic_floor``) raises tau_wic to at least that value: the bound still holds (a
  higher threshold only lowers the rate), and a detector so sure of its null models that their 99% quantile is
  1e-4 no longer calls a model a copy at a WIC its own classifier reads as "not watermarked".
- rank p-value of a suspect's WIC among K null models: (1 + #{null WIC >= suspect WIC}) / (K + 1), never below
  1 / (K + 1). Keys with a keyed-head imprint decide by an exact p-value instead (guard/evidence.py).

The decision itself is made in guard/verdict.py (``decide``), nowhere else.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from guardvla.config import GuardVLAError

def tau_sr(p_min: float, n: int, delta_sr: float) -> float:
    if n <= 0:
        raise GuardVLAError("tau_sr needs at least one rollout")
    return p_min + math.sqrt(math.log(1.0 / delta_sr) / (2 * n))


def sr_floor(rule: str, p_min: float, kappa: float, sr_clean: float | None) -> float:
    if rule == "absolute":
        return p_min
    if sr_clean is None:
        raise GuardVLAError("a relative SR floor needs the clean reference's success rate")
    return kappa * sr_clean


def dkw_epsilon(n0: int, beta: float) -> float:
    return math.sqrt(math.log(2.0 / beta) / (2 * n0))


def tau_wic(null_scores: Sequence[float], delta_wic: float, beta: float, floor: float = 0.0) -> dict[str, float]:
    s = np.asarray(null_scores, dtype=np.float64)
    if s.size == 0:
        raise GuardVLAError("tau_wic needs reference scores (no null model was scored)")
    quantile = float(np.quantile(s, 1.0 - delta_wic, method="higher"))
    tau = max(quantile, floor)
    eps = dkw_epsilon(s.size, beta)
    return {"tau_wic": tau, "tau_wic_quantile": quantile, "wic_floor": floor, "n0": int(s.size),
            "delta_wic": delta_wic, "dkw_epsilon": eps,
            "false_claim_bound": min(1.0, delta_wic + eps), "beta": beta,
            "per_query_fpr": float((s >= tau).mean())}


def rank_p_value(suspect_wic: float, null_wics: Sequence[float]) -> float:
    k = len(null_wics)
    return (1 + sum(w >= suspect_wic for w in null_wics)) / (k + 1)


def hoeffding_halfwidth(m: int, delta: float = 0.05) -> float:
    """Two-sided half-width of a mean of m scores in [0, 1] at confidence 1 - delta."""
    return math.sqrt(math.log(2.0 / delta) / (2 * max(m, 1)))
