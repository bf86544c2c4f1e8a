"""The fuzz study's cases (guardvla_fuzz.harness) as tests: every bad input ends as expected."""

from __future__ import annotations

import json

import pytest

from guardvla_fuzz import harness as Z


@pytest.fixture(scope="module")
def fuzz_run(tmp_path_factory):
    """Every kind but the hostile servers (a handful of those are below), once for this module."""
    work = tmp_path_factory.mktemp("fuzz")
    kinds = tuple(k for k in Z.KINDS if k != "hostile")
    return Z.run(work, work / "fuzz.json", kinds, generated=GENERATED)


GENERATED = 12
"""Generated cases per surface in CI (benchmarks/fuzz.py draws hundreds)."""


@pytest.mark.parametrize("surface", ["frame", "frame-openpi", "key", "config", "cli", "ledger", "dataset", "hostile"])
def test_every_generated_case_of_a_surface_ends_as_its_oracle_says(fuzz_run, surface):
    rows = [r for r in fuzz_run["cases"] if r.get("generated") and r["kind"] == surface]
    assert len(rows) >= GENERATED // 2, len(rows)
    wrong = [(r["input"], r["expected"], r["observed"], r["message"][:120]) for r in rows if not r["ok"]]
    assert not wrong, wrong


@pytest.mark.parametrize("kind", [k for k in Z.KINDS if k != "hostile"])
def test_every_bad_input_of_a_kind_ends_as_expected(fuzz_run, kind):
    rows = [r for r in fuzz_run["cases"] if r["kind"] == kind and not r.get("generated")]
    assert rows and (any(r["expected"] == Z.ACCEPTED for r in rows) or kind in ("lost", "tamper"))  # controls
    wrong = [(r["input"], r["expected"], r["observed"], r["message"][:120]) for r in rows if not r["ok"]]
    assert not wrong, wrong
    if kind != "lost":
        assert sum(r["expected"] != Z.ACCEPTED for r in rows) >= 5


def test_totals_and_the_server_survives(fuzz_run):
    assert fuzz_run["tracebacks"] == fuzz_run["accepted_bad"] == fuzz_run["server_errors"] == fuzz_run["lost"] == 0
    assert fuzz_run["undetected_tampers"] == 0 and fuzz_run["generated_cases"] >= 8 * GENERATED // 2
    assert fuzz_run["server_answering_after"] is True
    assert json.loads(json.dumps(fuzz_run))["cases_total"] == len(fuzz_run["cases"]) > 250


@pytest.mark.parametrize("mode", ["honest", "garbage", "nan-actions", "info-other-arch", "close-on-act", "silent"])
def test_verify_remote_against_a_hostile_server(tmp_path, mode):
    from guardvla.audit.server import AuditService, ServerConfig
    from guardvla.audit.suspect import LocalSuspect
    from guardvla.models import from_pretrained

    service = AuditService(LocalSuspect(from_pretrained(Z.task_checkpoint())), ServerConfig())
    cfg_args = ["--preset", "smoke", "--set", f"output_dir={tmp_path / 'runs'}", "--set",
                f"cache_dir={tmp_path / 'cache'}", "--set", "env.image_size=96", "--no-progress"]
    case = next(c for c in Z.hostile_cases(tmp_path, cfg_args, service) if c.input.startswith(mode + ":"))
    observed, message = case.run()
    assert observed == case.expected, message
