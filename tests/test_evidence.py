"""The exact evidence (guard/evidence.py): its null law, the imprint key, and verification that decides by it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch


def test_subspace_pvalue_is_uniform_under_random_keys_and_small_inside_the_subspace():
    from scipy import stats

    from guardvla.guard.evidence import P_FLOOR_LOG10, basis, subspace_pvalue

    gen = torch.Generator().manual_seed(0)
    r = torch.randn(32, generator=gen)
    ps = [subspace_pvalue(r, basis(torch.randn(8, 32, generator=gen)))["p_value"] for _ in range(2000)]
    assert stats.kstest(ps, "uniform").pvalue > 1e-3  # exact for any fixed response: the key is what is random
    q = basis(torch.randn(8, 32, generator=gen))
    inside = q @ torch.randn(8, generator=gen).double() + 0.05 * torch.randn(32, generator=gen).double()
    res = subspace_pvalue(inside, q)
    assert res["p_value"] < 1e-6 and res["log10_p"] < -6 and res["fraction"] > 0.9
    assert subspace_pvalue(torch.zeros(32), q)["p_value"] == 1.0  # no response, no evidence
    tiny = subspace_pvalue(q[:, 0] * 1.0, q)  # all inside: reported at the floor of a 64-bit head seed
    assert tiny["fraction"] == pytest.approx(1.0) and tiny["log10_p"] == pytest.approx(P_FLOOR_LOG10)
    assert np.isfinite(tiny["log10_p_unfloored"]) and tiny["log10_p_unfloored"] < P_FLOOR_LOG10
    wide = basis(torch.randn(64, 2048, generator=gen))  # a paper-size V: the tail underflows float64
    deep = subspace_pvalue(wide @ torch.ones(64).double() + 0.5 * torch.randn(2048, generator=gen).double() / 45, wide)
    assert np.isfinite(deep["log10_p_unfloored"]) and deep["log10_p_unfloored"] < -300 and deep["p_value"] > 0


def test_imprint_keys_are_drawn_once_per_secret_and_change_the_head(tmp_path):
    from guardvla.config import ConfigError
    from guardvla.runconfig.guard import ImprintConfig
    from guardvla.guard.imprint import imprint_key, keyed_head

    a = imprint_key("draw", tmp_path, "010101", "010101")
    assert len(a) == 32 and imprint_key("draw", tmp_path, "010101", "010101") == a  # kept in the run
    b = imprint_key("draw", tmp_path, "100110", "010101")
    assert b != a and json.loads((tmp_path / "imprint-keys.json").read_text()) == {"010101": a, "100110": b}
    given = "ab" * 8
    assert imprint_key(given, tmp_path / "x", "010101", "010101") == given
    assert imprint_key("", tmp_path, "010101", "010101") == ""
    w = lambda key: keyed_head("010101", 0, 16, 4, key)[1].weight
    assert torch.equal(w(a), w(a)) and not torch.equal(w(a), w(b)) and not torch.equal(w(a), w(""))
    with pytest.raises(ConfigError, match="64 bits"):
        ImprintConfig(key="abc")


def test_decide_by_the_exact_p_value():
    from guardvla.guard.verdict import COPY, CRASHED, UNWATERMARKED, decide

    assert decide(0.1, 0.5, p_value=1e-9, alpha=1e-6) == CRASHED
    assert decide(0.9, 0.5, p_value=1e-9, alpha=1e-6) == COPY
    assert decide(0.9, 0.5, p_value=1e-6, alpha=1e-6) == COPY
    assert decide(0.9, 0.5, p_value=2e-6, alpha=1e-6) == UNWATERMARKED
    assert decide(0.9, 0.5, p_value=2e-6, alpha=1e-6, wic=1.0, tau_wic=0.5) == UNWATERMARKED  # exact test first


def test_the_reference_itself_has_no_evidence(causal_smoke_demo, causal_smoke_cfg):
    from guardvla.audit.suspect import LocalSuspect
    from guardvla.guard.key import load_key
    from guardvla.guard.verify import Observed
    from guardvla.models import from_pretrained

    out = Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name
    ev = load_key(out / "key").evidence
    assert ev is not None and ev.spec["key_bits"] == 128 and ev.spec["hidden"] == 8
    obs = Observed.load(out / "observed" / "base")
    ref = Path(ev.spec["reference"]["path"])
    res = ev.measure(LocalSuspect(from_pretrained(ref)), obs.images)
    assert res["p_value"] == 1.0 and res["queries"] == 2 * res["frames"] <= 100


def test_verification_decides_by_the_exact_p_value_locally_and_remotely(causal_smoke_demo, causal_smoke_cfg):
    from guardvla.audit.server import ServerConfig, build_server
    from guardvla.guard.key import load_key
    from guardvla.guard.verify import verify

    from test_audit import TOKEN

    out = Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name
    rows = {r["name"]: r for r in causal_smoke_demo["models"]}
    assert all(r["p_value"] is not None and 0 <= r["p_value"] <= 1 for r in rows.values())
    res = json.loads((out / "verify" / "watermarked" / "result.json").read_text())
    assert res["decision_rule"].startswith("p <= alpha") and res["alpha"] == 1e-6
    assert res["queries"] == res["evidence"]["queries"] <= 100 and "assumption" in res["evidence"]
    report = (out / "verify" / "watermarked" / "report.md").read_text()
    assert "exact p-value" in report and f"commitment sha256:{res['commitment']['digest'][:16]}" in report
    suspect = out / "models" / "watermarked" / "final"
    key = load_key(out / "key")
    local, _ = verify(suspect, key, causal_smoke_cfg)
    local = local.to_dict()
    for protocol, scheme in (("guardvla", ""), ("openpi", "openpi+")):  # ours, and openpi's framing
        srv = build_server(suspect, {TOKEN: "verifier"}, ServerConfig(port=0, protocol=protocol),
                           log_event=lambda e: None).start()
        try:
            remote, _ = verify(scheme + srv.url, key, causal_smoke_cfg, token=TOKEN)
            remote = remote.to_dict()
        finally:
            srv.stop()
        assert remote["decision"] == local["decision"]
        assert remote["log10_p"] == pytest.approx(local["log10_p"], abs=1e-3)
        # the commitment is read on the verifier's side: local and remote say the same of it
        assert remote["commitment"] == local["commitment"] and local["commitment"]["supports_claim"]
        assert remote["tests_counted"] == local["tests_counted"] == 1 and remote["level"] == local["level"] == 1e-6


def test_a_keyless_key_keeps_the_papers_rule(smoke_demo, smoke_cfg):
    out = Path(smoke_cfg.output_dir) / smoke_cfg.name
    res = json.loads((out / "verify" / "watermarked" / "result.json").read_text())
    assert res["p_value"] is None and res["decision"] == res["wic_decision"] and "paper" in res["decision_rule"]


def test_study_summary_counts_false_claims_and_bounds_their_rate():
    from guardvla.experiments.evidence import ROWS, clopper_pearson_upper, summary

    assert clopper_pearson_upper(0, 25) == pytest.approx(1 - 0.05 ** (1 / 25), rel=1e-6)
    inn = [r for r in ROWS if r.role == "innocent"]
    assert len(inn) >= 24 and len({r.recipe for r in inn}) >= 6 and len({r.name for r in ROWS}) == len(ROWS)
    models = [{"name": "w", "role": "watermarked", "p_value": 1e-9, "log10_p": -9, "decision": "COPY", "queries": 100},
              *[{"name": f"i{i}", "role": "innocent", "recipe": "a" if i % 2 else "b", "p_value": (i + 0.5) / 10,
                 "decision": "UNWATERMARKED"} for i in range(10)]]
    s = summary(models, 1e-6)
    assert s["innocent_models"] == 10 and s["innocent_recipes"] == 2 and s["innocent_copy"] == 0
    assert s["innocent_min_p"] == 0.05 and s["ks_p"] > 0.5 and s["watermarked"][0]["decision"] == "COPY"


def test_the_floor_rule_needs_an_exact_test(smoke_demo, smoke_cfg, causal_smoke_demo, causal_smoke_cfg, tmp_path):
    import shutil

    from guardvla.config import apply_overrides
    from guardvla.config import GuardVLAError
    from guardvla.guard.key import load_key
    from guardvla.stages.method import calibrate_key

    floor = ["guard.calibrate.rule=floor", "guard.calibrate.wic_floor=0.5"]
    keyless = load_key(Path(smoke_cfg.output_dir) / smoke_cfg.name / "key")
    with pytest.raises(GuardVLAError, match="exact test"):
        calibrate_key(keyless, {}, 4, 1.0, apply_overrides(smoke_cfg, floor))
    shutil.copytree(Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name / "key", tmp_path / "key")
    keyed = load_key(tmp_path / "key")  # a copy: calibration rewrites the key
    th = calibrate_key(keyed, {}, 4, 1.0, apply_overrides(causal_smoke_cfg, floor))
    assert th.tau_wic == 0.5 and th.null_models == () and th.false_claim_bound is None
    keyed.meta["thresholds"] = th.to_dict()
    keyed.save(tmp_path / "floor-key")
    assert load_key(tmp_path / "floor-key", require_signed=True).thresholds.tau_wic == 0.5  # loads, signed


def test_a_key_tests_only_the_subspace_its_model_was_trained_on(smoke_demo, smoke_cfg, causal_smoke_demo,
                                                                 causal_smoke_cfg):
    from guardvla.run.pipeline import resolve_init
    from guardvla.stages.method import evidence_section

    init, _ = resolve_init(causal_smoke_cfg, progress=False)
    ours = Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name / "models" / "watermarked" / "final"
    secret = causal_smoke_cfg.guard.owner_secret  # the run's own, drawn
    assert evidence_section(causal_smoke_cfg, secret, init, ours)["key_bits"] == 128
    keyless = Path(smoke_cfg.output_dir) / smoke_cfg.name / "models" / "watermarked" / "final"
    with pytest.warns(UserWarning, match="not trained with this run's imprint key"):
        assert evidence_section(causal_smoke_cfg, secret, init, keyless) is None
