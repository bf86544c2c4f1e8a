"""The decision is made in one place (guard/verdict.py): the rule, the typed verdict and thresholds, and a check
that no other module of the package assigns a decision string."""

import math
import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guardvla.config import GuardVLAError
from guardvla.guard import thresholds as T
from guardvla.guard.verdict import (COPY, CRASHED, DECISIONS, INCONCLUSIVE, UNWATERMARKED, Thresholds, Verdict,
                                    decide)

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "guardvla"
LITERAL = re.compile(r"""["'](COPY|CRASHED|UNWATERMARKED|INCONCLUSIVE)["']""")
ALLOWED: dict[str, str] = {}
"""path (relative to the package) -> why it may hold a decision literal outside guard/verdict.py: none today."""

TH = {"tau_wic": 0.4, "p_min": 0.3, "delta_sr": 0.05, "delta_wic": 0.01, "beta": 0.05, "n0": 10,
      "null_wics": [0.1, 0.2], "null_models": ["a", "b"], "suite": "metaworld:x", "views": 2,
      "reference_histogram": [1, 2], "a_later_field": {"kept": True}}


def test_no_module_but_the_verdict_writes_a_decision_string():
    found = []
    for p in sorted(PACKAGE.rglob("*.py")):
        rel = p.relative_to(PACKAGE).as_posix()
        if rel == "guard/verdict.py" or rel in ALLOWED:
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if LITERAL.search(line):
                found.append(f"{rel}:{i}: {line.strip()[:90]}")
    assert not found, "decision literals outside guard/verdict.py (import its constants):\n" + "\n".join(found)


def test_the_check_sees_a_literal(tmp_path):
    assert LITERAL.search('decision = "COPY" if p <= a else "UNWATERMARKED"')
    assert LITERAL.search("x == 'CRASHED'") and not LITERAL.search("decision == COPY")


@settings(max_examples=300, deadline=None)
@given(sr=st.floats(0, 1), tau=st.floats(-1, 2), p=st.one_of(st.none(), st.floats(0, 1)),
       alpha=st.floats(1e-12, 0.5), wic=st.one_of(st.none(), st.floats(0, 1)), tau_w=st.floats(0, 1),
       committed=st.booleans())
def test_decide_gates_on_sr_then_reads_the_exact_test_first(sr, tau, p, alpha, wic, tau_w, committed):
    d = decide(sr, tau, p_value=p, alpha=alpha, wic=wic, tau_wic=tau_w, committed=committed)
    assert d in DECISIONS
    if sr < tau:
        assert d == CRASHED
    elif p is not None:  # no claim without a commitment made before the suspect
        assert d == (UNWATERMARKED if p > alpha else COPY if committed else INCONCLUSIVE)
    elif wic is not None:
        assert d == (COPY if wic >= tau_w else UNWATERMARKED)
    else:
        assert d == INCONCLUSIVE


def test_decide_refuses_a_reading_without_its_level():
    with pytest.raises(GuardVLAError, match="alpha"):
        decide(0.9, 0.5, p_value=1e-9)
    with pytest.raises(GuardVLAError, match="tau_wic"):
        decide(0.9, 0.5, wic=0.9)


def test_thresholds_round_trip_and_hold_the_sr_gate():
    th = Thresholds.from_dict(TH)
    assert th.to_dict() == {**Thresholds(tau_wic=0.4, p_min=0.3, delta_sr=0.05).to_dict(), **TH}
    assert Thresholds.from_dict(th.to_dict()) == th
    assert th.null_wics == (0.1, 0.2) and th.extra == {"a_later_field": {"kept": True}}
    assert th.tau_sr(200) == pytest.approx(0.3 + math.sqrt(math.log(20) / 400)) == T.tau_sr(0.3, 200, 0.05)


@pytest.mark.parametrize("change, message", [
    ({"tau_wic": 0.0}, "0 < tau_wic"), ({"tau_wic": 1.5}, "outside"), ({"delta_sr": 1.0}, "delta_sr"),
    ({"p_min": "0.3"}, "not a number"), ({"beta": math.nan}, "outside"), ({"tau_wic": True}, "not a number"),
    ({"p_min": None}, "p_min is null"), ({"tau_wic": None}, "not a number")])
def test_bad_thresholds_are_refused_on_one_line(change, message):
    with pytest.raises(GuardVLAError, match=message) as e:
        Thresholds.from_dict({**TH, **change})
    assert "\n" not in str(e.value)


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.sampled_from(["tau_wic", "p_min", "delta_sr", "beta", "kappa", "n0"]),
                       st.one_of(st.none(), st.booleans(), st.floats(allow_nan=True), st.text(max_size=3),
                                 st.integers(-3, 3)), max_size=6))
def test_generated_thresholds_load_or_are_refused_cleanly(d):
    try:
        th = Thresholds.from_dict(d)
    except GuardVLAError as e:
        assert "\n" not in str(e)
        return
    assert 0 < th.tau_wic <= 1 and 0 < th.delta_sr < 1 and 0 <= th.p_min <= 1


def test_a_verdict_round_trips_and_refuses_an_unknown_decision():
    v = Verdict(suspect="s", decision=COPY, rule="p <= alpha", sr=0.9, tau_sr=0.5, mode="local", p_value=1e-9,
                alpha=1e-6, rank_p=0.25, wic=0.8, tau_wic=0.4, queries=10, warnings=["w"],
                timings={"rollout_seconds": 1.0}, details={"per_task": {}})
    d = v.to_dict()
    assert d["decision_rule"] == "p <= alpha" and d["null_rank_p"] == 0.25 and d["per_task"] == {}
    assert Verdict.from_dict(d) == v and v.copy and not v.crashed
    with pytest.raises(GuardVLAError, match="MAYBE"):
        Verdict(suspect="s", decision="MAYBE", rule="", sr=1.0, tau_sr=0.5, mode="local")
    with pytest.raises(GuardVLAError, match="tau_sr"):
        Verdict.from_dict({"suspect": "s", "decision": COPY, "sr": 1.0})
