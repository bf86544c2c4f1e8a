"""The verdict: the thresholds a key holds, the one rule that decides, and the result every verification returns.

To change how an ownership decision is made, change ``decide`` here: it is the only code that assigns
CRASHED / UNWATERMARKED / COPY / INCONCLUSIVE. Every path (local, remote, infer-only, the behaviour-level
watermark, the studies) calls it and returns a ``Verdict``.

- ``Thresholds``: one verification condition's calibrated thresholds (the paper's Appendix B, guard/thresholds.py
  for the formulas), validated when read from a key; ``tau_sr(n)`` is the SR gate for n rollouts.
- ``decide``: the SR gate first (SR < tau_sr: CRASHED); then the exact test when there is one (COPY when
  p <= alpha / K, K the tests counted, and the key was committed to before the suspect: guard/commitment.py;
  without that commitment INCONCLUSIVE), else the paper's rule (COPY when WIC >= tau_wic); nothing read:
  INCONCLUSIVE.
- ``Verdict``: the decision with the numbers it rests on. ``p_value`` is the exact test's alone; a WIC's rank among
  null models is ``rank_p``. ``to_dict`` gives the flat record the results files hold.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from guardvla.errors import GuardVLAError
from guardvla.guard import thresholds as T

CRASHED, UNWATERMARKED, COPY = "CRASHED", "UNWATERMARKED", "COPY"
INCONCLUSIVE = "INCONCLUSIVE"
"""The SR gate passed but no evidence could be read (a suspect reached through openpi's infer alone)."""
DECISIONS = (CRASHED, UNWATERMARKED, COPY, INCONCLUSIVE)

RULE_EXACT = "p <= alpha / {tests} ({method}, exact; {tests} test(s) counted; a commitment before the suspect)"
RULE_WIC = "WIC >= tau_wic (the paper's rule)"
RULE_SR_ONLY = "SR >= tau_sr only (infer-only access)"

_UNIT = (0.0, 1.0)
RANGES: dict[str, tuple[float, float]] = {
    "tau_wic": _UNIT, "wic_floor": _UNIT, "tau_wic_quantile": _UNIT, "clean_reference_sr": _UNIT,
    "delta_sr": _UNIT, "delta_wic": _UNIT, "p_min": _UNIT, "kappa": _UNIT, "beta": _UNIT,
    "tau_sr_at_calibration_n": (-math.inf, math.inf), "dkw_epsilon": (0.0, math.inf),
    "false_claim_bound": (0.0, math.inf), "per_query_fpr": _UNIT,
}
"""The closed range of every numeric threshold field (more fields are allowed, unchecked)."""
STRICT = {"tau_wic": "0 < tau_wic <= 1 (0 would call every model a copy)", "delta_sr": "0 < delta_sr < 1",
          "delta_wic": "0 < delta_wic < 1"}


def decide(sr: float, tau_sr: float, *, p_value: float | None = None, alpha: float | None = None,
           wic: float | None = None, tau_wic: float | None = None, committed: bool = True) -> str:
    """The decision: CRASHED below the SR gate; else by the exact p-value when given (``alpha``: the level, the
    key's alpha divided by the tests counted), else by the WIC when given, else INCONCLUSIVE (nothing was tested).
    An exact p-value at or below the level without a commitment that predates the suspect (``committed`` False)
    is INCONCLUSIVE, never COPY: a key chosen after seeing the suspect can match any model."""
    if sr < tau_sr:
        return CRASHED
    if p_value is not None:
        if alpha is None:
            raise GuardVLAError("an exact p-value decides only against a level alpha")
        if p_value > alpha:
            return UNWATERMARKED
        return COPY if committed else INCONCLUSIVE
    if wic is not None:
        if tau_wic is None:
            raise GuardVLAError("a WIC decides only against a threshold tau_wic")
        return COPY if wic >= tau_wic else UNWATERMARKED
    return INCONCLUSIVE


def threshold_problems(th: Any, where: str = "thresholds") -> list[str]:
    """What is wrong with one condition's thresholds as stored (empty: nothing): non-numbers, non-finite values,
    out of range."""
    if not isinstance(th, dict):
        return [f"{where} is a {type(th).__name__}, not an object"]
    out = []
    for name, (lo, hi) in RANGES.items():
        if name not in th:
            continue
        v = th[name]
        if v is None and name != "tau_wic":  # not computed (the floor rule has no null models)
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            out.append(f"{where}.{name} is {v!r}, not a number")
        elif not math.isfinite(v) or not lo <= v <= hi:
            out.append(f"{where}.{name} = {v!r} is outside [{lo:g}, {hi:g}]")
        elif name in STRICT and (v <= 0 or (name != "tau_wic" and v >= 1)):
            out.append(f"{where}.{name} = {v!r}: {STRICT[name]}")
    out += [f"{where} has no {f}" for f in ("tau_wic", "p_min", "delta_sr") if th.get(f) is None and f not in th]
    return out


@dataclass(frozen=True)
class Thresholds:
    """One verification condition's thresholds, as calibrated (stages/method.calibrate_key). Keys written before
    a field existed read it as its default."""

    tau_wic: float
    p_min: float
    delta_sr: float
    rule: str = "null"
    sr_floor: str = "absolute"
    kappa: float | None = None
    clean_reference_sr: float | None = None
    tau_sr_at_calibration_n: float | None = None
    calibration_n: int | None = None
    tau_wic_quantile: float | None = None
    wic_floor: float = 0.0
    n0: int = 0
    delta_wic: float | None = None
    dkw_epsilon: float | None = None
    false_claim_bound: float | None = None
    beta: float | None = None
    per_query_fpr: float | None = None
    null_models: tuple[str, ...] = ()
    null_wics: tuple[float, ...] = ()
    null_wic_by_model: dict[str, float] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    reference_histogram: tuple[int, ...] = ()
    views: int | None = None
    suite: str | None = None
    null_attack: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    """Fields this version does not know (kept, so a key round-trips)."""

    def tau_sr(self, n: int) -> float:
        """The SR gate for ``n`` benign rollouts (one-sided Hoeffding above p_min)."""
        return T.tau_sr(self.p_min, n, self.delta_sr)

    @classmethod
    def from_dict(cls, d: Any, where: str = "thresholds") -> "Thresholds":
        problems = threshold_problems(d, where)
        if not problems:  # present but null
            problems = [f"{where}.{f} is null" for f in ("p_min", "delta_sr") if d[f] is None]
        if problems:
            raise GuardVLAError(f"bad thresholds: {'; '.join(problems[:3])}")
        known = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        kw = {k: v for k, v in d.items() if k in known}
        for k in ("null_models", "null_wics", "warnings", "reference_histogram"):
            if k in kw:
                kw[k] = tuple(kw[k] or ())
        return cls(**kw, extra={k: v for k, v in d.items() if k not in known})

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "extra"}
        for k in ("null_models", "null_wics", "warnings", "reference_histogram"):
            d[k] = list(d[k])
        if d["null_attack"] is None:
            del d["null_attack"]
        return {**d, **self.extra}


@dataclass
class Verdict:
    """One verification's result: the decision, the rule that made it and the numbers it rests on. ``details``
    holds the rest of the record (per-task SR and WIC, the evidence record, the conditions, ...)."""

    suspect: str
    decision: str
    rule: str
    sr: float
    tau_sr: float
    mode: str
    p_value: float | None = None
    """The exact test's p-value (None without one)."""
    alpha: float | None = None
    rank_p: float | None = None
    """The WIC's rank among the null models' (never below 1 / (K + 1)): not an exact p-value."""
    wic: float | None = None
    tau_wic: float | None = None
    queries: int = 0
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, Any] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.decision not in DECISIONS:
            raise GuardVLAError(f"verdict decision {self.decision!r} is none of {', '.join(DECISIONS)}")

    @property
    def copy(self) -> bool:
        return self.decision == COPY

    @property
    def crashed(self) -> bool:
        return self.decision == CRASHED

    def to_dict(self) -> dict[str, Any]:
        """The flat record results files hold (``decision_rule`` and ``null_rank_p`` name rule and rank_p)."""
        core = {"suspect": self.suspect, "decision": self.decision, "decision_rule": self.rule, "sr": self.sr,
                "tau_sr": self.tau_sr, "p_value": self.p_value, "alpha": self.alpha, "null_rank_p": self.rank_p,
                "wic": self.wic, "tau_wic": self.tau_wic, "queries": self.queries, "mode": self.mode,
                "warnings": list(self.warnings), "timings": dict(self.timings)}
        return {**core, **self.details}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Verdict":
        names = {"suspect", "decision", "decision_rule", "sr", "tau_sr", "p_value", "alpha", "null_rank_p", "wic",
                 "tau_wic", "queries", "mode", "warnings", "timings"}
        missing = [k for k in ("suspect", "decision", "sr", "tau_sr") if k not in d]
        if missing:
            raise GuardVLAError(f"a verdict record needs {', '.join(missing)}")
        return cls(suspect=d["suspect"], decision=d["decision"], rule=d.get("decision_rule", ""), sr=d["sr"],
                   tau_sr=d["tau_sr"], mode=d.get("mode", ""), p_value=d.get("p_value"), alpha=d.get("alpha"),
                   rank_p=d.get("null_rank_p"), wic=d.get("wic"), tau_wic=d.get("tau_wic"),
                   queries=int(d.get("queries") or 0), warnings=list(d.get("warnings") or []),
                   timings=dict(d.get("timings") or {}), details={k: v for k, v in d.items() if k not in names})


__all__ = ["COPY", "CRASHED", "UNWATERMARKED", "INCONCLUSIVE", "DECISIONS", "Thresholds", "Verdict", "decide",
           "threshold_problems"]
