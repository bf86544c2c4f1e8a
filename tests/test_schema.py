"""The schemas of records read from outside (guardvla/schema.py): a key with a field out of its schema is refused
on one line even when validly re-signed, a nested record gives one line (no RecursionError), and generated
records are either valid or refused on one line."""

import json
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from guardvla.errors import GuardVLAError
from guardvla.schema import MAX_DEPTH, EvidenceSection, Receipt, check, depth, load_json
from guardvla.signing import Identity


@pytest.fixture
def key_copy(causal_smoke_demo, causal_smoke_cfg, tmp_path):
    out = Path(causal_smoke_cfg.output_dir) / causal_smoke_cfg.name
    return shutil.copytree(out / "key", tmp_path / "key")


def _resign(folder: Path, change) -> None:
    """Change key.json as ``change`` says, recompute the checksums and re-sign: a key anyone could make."""
    from guardvla.guard.key import FILES, sign_key
    from guardvla.io import sha256_file

    meta = json.loads((folder / "key.json").read_text())
    change(meta)
    (folder / "key.json").write_text(json.dumps(meta))
    (folder / "checksums.json").write_text(json.dumps({f: sha256_file(folder / f) for f in FILES}))
    sign_key(folder, Identity.generate())


@pytest.mark.parametrize("field,value,rule", [
    ("imprint_key", "zz", "imprint_key"), ("method", "evil", "method"), ("alpha", 0.5, "alpha"),
    ("frames", 10**9, "frames"), ("imprint_key", "ab" * 200, "imprint_key"), ("hidden", "8", "hidden")])
def test_a_key_out_of_its_schema_fails_key_verify_even_when_validly_signed(key_copy, field, value, rule):
    from guardvla.guard.key import check_key, load_key

    _resign(key_copy, lambda m: m["evidence"].__setitem__(field, value))
    rep = check_key(key_copy)
    assert not rep["ok"] and len(rep["problems"]) == 1
    assert f"evidence.{rule}" in rep["problems"][0] or f"evidence: {rule}" in rep["problems"][0]
    assert "\n" not in rep["problems"][0]
    with pytest.raises(GuardVLAError):
        load_key(key_copy, require_signed=True)


def test_a_nested_signature_gives_one_line(key_copy, capsys):
    from guardvla.cli.main import main

    (key_copy / "signature.json").write_text("[" * 100_000 + "]" * 100_000)
    assert main(["key", "verify", str(key_copy)]) == 1
    out = json.loads(capsys.readouterr().out)
    assert any(f"nested deeper than {MAX_DEPTH}" in p for p in out["problems"])


def test_depth_is_counted_without_recursion():
    deep: list = []
    for _ in range(50_000):
        deep = [deep]
    assert depth(deep) == MAX_DEPTH + 1 and depth({"a": [1, {"b": []}]}) == 4
    with pytest.raises(GuardVLAError, match="nested deeper"):
        check(Receipt, {"x": deep}, "receipt r.json")


def test_load_json_refuses_big_and_broken_files_on_one_line(tmp_path):
    p = tmp_path / "r.json"
    p.write_bytes(b"\xff\xfe")
    with pytest.raises(GuardVLAError, match="not valid JSON"):
        load_json(p, "r.json")
    with pytest.raises(GuardVLAError, match="cannot be read"):
        load_json(tmp_path / "none.json", "none.json")


GOOD = {"method": "keyed-subspace", "secret": "101001", "imprint_key": "ab" * 16, "seed": 0, "hidden": 8,
        "dim": 32, "alpha": 1e-6, "frames": 50, "view_index": [0], "carrier": "residual", "carrier_config": {}}
JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
                    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=8), c, max_size=3),
                    max_leaves=8)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(field=st.sampled_from(sorted(GOOD)), value=JSON)
def test_a_generated_evidence_section_is_valid_or_refused_on_one_line(field, value):
    spec = {**GOOD, field: value}
    try:
        got = check(EvidenceSection, spec, "key.json: evidence")
    except GuardVLAError as e:
        assert "\n" not in str(e) and str(e).startswith("key.json: evidence: ")
        return
    # accepted: every field is within its rule
    assert 0 < got.alpha <= 0.05 and 1 <= got.frames <= 100_000 and set(got.imprint_key) <= set("0123456789abcdef")
    assert isinstance(got.hidden, int) and not isinstance(got.hidden, bool)


@pytest.mark.parametrize("name", ["../x", "/etc/passwd", "", "a\nb", "\x1b[31mred", "Upper", "a/b", "x" * 65, ".hidden"])
def test_registry_add_refuses_a_name_outside_the_grammar(key_copy, tmp_path, capsys, name):
    from guardvla.cli.main import main

    db = tmp_path / "registry.db"
    assert main(["registry", "add", name, "--key", str(key_copy), "--registry", str(db)]) == 2
    err = capsys.readouterr().err.strip()
    assert "is not allowed" in err and "\n" not in err
    assert main(["registry", "add", "quick-wm.v1_2", "--key", str(key_copy), "--registry", str(db)]) == 0


@settings(max_examples=200, deadline=None)
@given(name=st.text(max_size=70))
def test_a_generated_name_is_refused_or_safe(name):
    from guardvla.schema import model_name

    try:
        model_name(name)
    except GuardVLAError as e:
        assert "\n" not in str(e)
        return
    assert "/" not in name and name not in (".", "..") and name.isascii() and name.isprintable()
    assert 1 <= len(name) <= 64 and name == name.lower()


def test_a_receipt_out_of_its_schema_is_refused_on_one_line(tmp_path, capsys):
    from guardvla.cli.main import main
    from guardvla.ledger import Registry

    db = tmp_path / "registry.db"
    Registry(db).close()
    bad = tmp_path / "receipt.json"
    bad.write_text(json.dumps({"format": "guardvla-audit-head/1", "registry_id": "ab" * 16, "audit_id": "1",
                               "row_hash": "0" * 64, "public_key": "0" * 64, "signature": "0" * 128}))
    assert main(["audit", "verify", "--registry", str(db), "--receipt", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "audit_id" in err and "\n" not in err


@pytest.mark.parametrize("item,rule", [("train.lr=inf", "finite"), ("train.lr=nan", "finite"),
                                       ("train.steps=" + "1" + "0" * 100, "64 bits"),
                                       ("train.steps=1e100", "expects an integer"),
                                       ("name=" + "x" * 5000, "at most 4096")])
def test_set_values_out_of_range_are_refused(item, rule):
    from guardvla.config import ConfigError, apply_overrides
    from guardvla.run.presets import get_preset

    with pytest.raises(ConfigError, match=rule):
        apply_overrides(get_preset("smoke"), [item])


ARRAYS = st.fixed_dictionaries({
    "__ndarray__": st.binary(max_size=64),
    "dtype": st.sampled_from(["uint8", "float32", "float64", "int64", "bool", "object", "<U3", "", 5]),
    "shape": st.one_of(st.lists(st.one_of(st.integers(-2, 2**64 - 1), st.sampled_from([0, 1, 2**31, 2**63])),
                                max_size=8), st.text(max_size=3), st.none())})
FRAMES = st.recursive(st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.binary(max_size=8)
                      | st.text(max_size=8) | ARRAYS,
                      lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6) | st.integers(), c,
                                                                            max_size=3), max_leaves=12)


@settings(max_examples=300, deadline=None)
@given(msg=FRAMES)
def test_a_generated_frame_decodes_to_a_map_or_is_refused_by_the_protocol(msg):
    import msgpack

    from guardvla.audit import protocol as P

    try:
        data = msgpack.packb(msg, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return  # not a msgpack value at all
    try:
        got = P.decode(data)
    except P.ProtocolError as e:
        assert "\n" not in str(e) and len(str(e)) < 400
        return
    assert isinstance(got, dict) and "__ndarray__" not in got
