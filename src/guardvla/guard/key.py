"""The ownership key: everything the owner needs to verify a suspect, in one folder with checksums.

    <key>/key.json                   secret, carrier config, views, co-training config, thresholds, the
                                     reference (null) WICs, the protected model's architecture fingerprint
    <key>/trigger_projector.safetensors
    <key>/classifier_head.safetensors
    <key>/checksums.json             sha256 of the three files above
    <key>/signature.json             the owner's Ed25519 signature of checksums.json (guardvla.signing)
    <key>/commitment.json            the release's commitment to its imprint keys (guard/commitment.py), when made

A key is content-addressed: its digest is the sha256 of checksums.json, so any change is another key. The
checksums alone only catch accidents (anyone can recompute them); the signature says who made the key, and the
registry pins each model's signer. ``load_key`` refuses a key whose files were changed, whose signature does not
hold, whose thresholds are out of range (``require_signed``: an unsigned one too); ``check_key`` lists every
problem of a key folder; ``check_compatible`` refuses a suspect whose interface (the shapes the swap needs)
differs from the protected model's.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch.nn as nn

from guardvla import constants as K
from guardvla.carriers import carrier_from_record
from guardvla.config import GuardVLAError
from guardvla.runconfig.guard import CotrainConfig
from guardvla.guard.commitment import FILE as COMMITMENT
from guardvla.guard.evidence import EvidenceKey
from guardvla.guard.trigger import ClassifierHead, new_trigger_modules
from guardvla.guard.verdict import Thresholds, threshold_problems
from guardvla.io import atomic_write_json, sha256_file
from guardvla.models import VLA
from guardvla.models.base import architecture
from guardvla.schema import Checksums, EvidenceSection, Signature, check, load_json, read_json
from guardvla.signing import ALGORITHM, Identity, verify

FORMAT = "guardvla-key/1"
FILES = ("key.json", "trigger_projector.safetensors", "classifier_head.safetensors")
SIGNATURE = "signature.json"

def suite_id(env, views: int | None = None) -> str:
    """Names a verification condition in a key's thresholds: a suite (an EnvConfig's backend and tasks) and, when
    the suspect reads another number of camera views than the protected model (``views``), that number."""
    suite = f"{env.backend}:{','.join(env.tasks)}"
    return suite if views is None else f"{suite}|views={views}"


def base_suite(condition: str) -> str:
    """The suite of a verification condition (suite_id), without its views part."""
    return condition.split("|")[0]


@dataclass
class OwnershipKey:
    meta: dict[str, Any]
    projector: nn.Module
    head: ClassifierHead
    path: Path | None = None
    reused: bool = False
    """Set by cotrain_key when it returned the key already trained from the same inputs (not saved)."""
    signer: str | None = None
    """The public key (hex) of the valid signature the loaded key carries (None: unsigned)."""

    @property
    def calibrated(self) -> bool:
        return bool(self.meta.get("thresholds"))

    @property
    def thresholds(self) -> Thresholds:
        """The thresholds of the suite the key was calibrated on first (its ``suite`` field)."""
        if not self.calibrated:
            raise GuardVLAError(f"ownership key {self.path} is not calibrated: run `guardvla calibrate` first")
        return Thresholds.from_dict(self.meta["thresholds"])

    def thresholds_for(self, suite: str) -> Thresholds:
        """The thresholds calibrated for ``suite`` (see suite_id) when the key has them, else those of its suite
        without the views condition, else the first ones: per-query scores depend on the scenes and on what the
        model reads, so a threshold holds where its null models ran."""
        own = self.meta.get("suite_thresholds", {})
        th = own.get(suite) or own.get(base_suite(suite))
        return Thresholds.from_dict(th, f"suite_thresholds[{suite}]") if th else self.thresholds

    def covering(self, suite: str) -> list[Thresholds]:
        """The key's covering thresholds for ``suite`` (guardvla calibrate --null-attack with an attack that keeps
        the input: null models fine-tuned hard, say): a change the verifier cannot observe on a suspect, so each
        applies to every suspect verified there, and the strictest of them and the suite's own is used."""
        return [Thresholds.from_dict(t, f"covering_thresholds[{k}]")
                for k, t in self.meta.get("covering_thresholds", {}).items() if t.get("suite") == suite]

    @property
    def evidence(self):
        """The exact test's section (guard/evidence.EvidenceKey), or None for a key without one (the paper's
        recipe, keyless imprints): such keys decide by WIC against tau_wic."""

        spec = self.meta.get("evidence")
        return EvidenceKey(spec) if spec else None

    @property
    def imprint_key(self) -> str | None:
        """The imprint key the exact test reads (None: no exact test)."""
        spec = self.meta.get("evidence")
        return spec.get("imprint_key") or None if spec else None

    @property
    def commitment_path(self) -> Path | None:
        return None if self.path is None else self.path / COMMITMENT

    @property
    def cotrain(self) -> CotrainConfig:
        return CotrainConfig.from_dict(self.meta["cotrain"])

    def carrier(self):
        return carrier_from_record(self.meta["carrier"], self.meta["carrier_config"])

    @property
    def trigger_digest(self) -> str:
        """Identifies what a suspect's per-query scores depend on: the trigger modules and the trigger input
        (not the thresholds), so cached scores survive a recalibration."""
        if self.path is None:
            raise GuardVLAError("an unsaved ownership key has no digest")
        sums = json.loads((self.path / "checksums.json").read_text())
        what = [sums["trigger_projector.safetensors"], sums["classifier_head.safetensors"], *self.trigger_input_spec]
        return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]

    @property
    def trigger_input_spec(self) -> list:
        """What the trigger queries are made of besides the modules: input kind, secret, carrier, views."""
        m = self.meta
        return [m["cotrain"]["trigger_input"], m["owner_secret"], m["carrier"], m["carrier_config"], m["views"]]

    def check_compatible(self, model: VLA | dict[str, Any], wider_vision: bool = False) -> None:
        """``model``: a loaded suspect or its architecture record (a remote suspect's ``info``); ``wider_vision``:
        V may have more output channels than the key's (an alignment maps them back, guard/align.py)."""
        want, got = self.meta["architecture"], model if isinstance(model, dict) else architecture(model)
        loose = ("vision_out_dim",) if wider_vision else ()
        diff = [f"{k}={got.get(k)!r} (key: {v!r})" for k, v in want.items() if got.get(k) != v
                and not (k in loose and isinstance(got.get(k), int) and got[k] >= v)]
        if diff:
            raise GuardVLAError(f"the suspect does not fit this key's trigger modules: {', '.join(diff)}")

    def save(self, folder: str | Path, identity=None) -> Path:
        """Write the key atomically (a temporary folder renamed into place), signed by ``identity`` (default:
        guardvla.signing's; ``False``: unsigned)."""
        from safetensors.torch import save_file

        folder = Path(folder)
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
        try:
            (tmp / "key.json").write_text(json.dumps({"format": FORMAT, **self.meta}, indent=2) + "\n")
            save_file({k: v.contiguous() for k, v in self.projector.state_dict().items()},
                      str(tmp / "trigger_projector.safetensors"))
            save_file({k: v.contiguous() for k, v in self.head.state_dict().items()},
                      str(tmp / "classifier_head.safetensors"))
            (tmp / "checksums.json").write_text(json.dumps({f: sha256_file(tmp / f) for f in FILES}, indent=2) + "\n")
            self.signer = None if identity is False else sign_key(tmp, identity)["public_key"]
            tmp.chmod(0o755)
            if (folder / COMMITMENT).is_file():  # the release's commitment outlives a recalibration
                shutil.copy2(folder / COMMITMENT, tmp / COMMITMENT)
            if folder.exists():
                shutil.rmtree(folder)
            tmp.rename(folder)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.path = folder
        return folder


def evidence_problems(spec: dict[str, Any] | None) -> list[str]:
    """What is wrong with a key's evidence section (its schema: guardvla/schema.EvidenceSection)."""
    if spec is None:
        return []
    try:
        check(EvidenceSection, spec, "evidence")
    except GuardVLAError as e:
        return [str(e)]
    if spec["hidden"] >= spec["dim"]:
        return [f"evidence.hidden = {spec['hidden']} must be below evidence.dim = {spec['dim']}"]
    return []


def meta_problems(meta: dict[str, Any]) -> list[str]:
    """What is wrong with the fields the trigger input is made of: the views, the secret, the carrier."""

    out = []
    views = meta.get("views")
    if not isinstance(views, list) or not views or not all(v in K.IMAGE_KEYS for v in views):
        out.append(f"views = {str(views)[:40]}: a list of view names ({', '.join(K.IMAGE_KEYS)})")
    for f in ("owner_secret", "carrier"):
        if not isinstance(meta.get(f), str):
            out.append(f"{f} is not a string")
    for f in ("architecture", "cotrain", "carrier_config"):
        if not isinstance(meta.get(f), dict):
            out.append(f"{f} is not a map")
    return out


def signature_bytes(folder: Path) -> bytes:
    """What the owner signs: the key's checksums.json, byte for byte."""
    return (Path(folder) / "checksums.json").read_bytes()


def sign_key(folder: str | Path, identity=None) -> dict[str, str]:
    """Sign the key in ``folder`` (its checksums.json) with ``identity`` (default: guardvla.signing's)."""

    folder = Path(folder)
    ident = identity or Identity.load()
    rec = {"algorithm": ALGORITHM, "public_key": ident.public_hex, "signed": "checksums.json",
           "signature": ident.sign(signature_bytes(folder))}
    atomic_write_json(folder / SIGNATURE, rec)
    return rec


def key_signer(folder: str | Path) -> str | None:
    """The public key (hex) whose valid signature the key carries; None when unsigned; raises on a bad one."""

    p = Path(folder) / SIGNATURE
    if not p.is_file():
        return None
    rec = read_json(p, Signature, f"ownership key {folder}: {SIGNATURE}")
    pub, sig = rec.public_key, rec.signature
    if rec.algorithm != ALGORITHM or not verify(pub, sig, signature_bytes(folder)):
        raise GuardVLAError(f"ownership key {folder}: its signature does not hold (the key was changed after "
                            f"{pub[:16] if isinstance(pub, str) else '?'} signed it)")
    return pub


def check_key(folder: str | Path, require_signed: bool = True) -> dict[str, Any]:
    """Every check of a key folder: ``{ok, digest, signer, problems}`` (``guardvla key verify``)."""
    folder = Path(folder)
    problems, signer, digest = [], None, None
    try:
        key = load_key(folder, require_signed=require_signed)
        signer = key.signer
        digest = sha256_file(folder / "checksums.json")
        if not key.calibrated:
            problems.append("not calibrated (no thresholds): run `guardvla calibrate`")
    except GuardVLAError as e:
        problems.append(str(e))
    return {"key": str(folder), "ok": not problems, "digest": digest, "signer": signer, "problems": problems}


def load_key(folder: str | Path, require_signed: bool = False) -> OwnershipKey:
    """The key in ``folder``, refused (one-line GuardVLAError) when a file is missing or changed, its signature
    does not hold (or is absent, with ``require_signed``), or its thresholds or evidence are out of range."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = Path(folder)
    if not (folder / "checksums.json").is_file():
        raise GuardVLAError(f"no ownership key at {folder} (expected checksums.json and {', '.join(FILES)})")
    sums = load_json(folder / "checksums.json", f"ownership key {folder}: checksums.json")
    check(Checksums, sums, f"ownership key {folder}: checksums.json")
    for f in FILES:
        if not (folder / f).is_file():
            raise GuardVLAError(f"ownership key {folder} is incomplete: {f} is missing")
        if sums.get(f) != sha256_file(folder / f):
            raise GuardVLAError(f"ownership key {folder} was modified: {f} does not match its checksum")
    signer = key_signer(folder)
    if signer is None and require_signed:
        raise GuardVLAError(f"ownership key {folder} is not signed (its owner signs it: guardvla key sign {folder})")
    meta = load_json(folder / "key.json", f"ownership key {folder}: key.json")
    if not isinstance(meta, dict) or meta.pop("format", None) != FORMAT:
        raise GuardVLAError(f"ownership key {folder} has an unknown format (expected {FORMAT})")
    problems = threshold_problems(meta["thresholds"]) if meta.get("thresholds") else []
    for section in ("suite_thresholds", "covering_thresholds"):
        for suite, th in (meta.get(section) or {}).items():
            problems += threshold_problems(th, f"{section}[{suite}]")
    problems += evidence_problems(meta.get("evidence"))
    problems += meta_problems(meta)
    if problems:
        raise GuardVLAError(f"ownership key {folder} has bad thresholds or fields: {'; '.join(problems[:3])}")
    try:
        arch = meta["architecture"]
        p_t, h_c = new_trigger_modules(arch["vision_out_dim"], arch["projector_hidden"], arch["hidden_size"],
                                       CotrainConfig.from_dict(meta["cotrain"]))
        p_t.load_state_dict(load_file(str(folder / "trigger_projector.safetensors")))
        h_c.load_state_dict(load_file(str(folder / "classifier_head.safetensors")))
    except (KeyError, TypeError, ValueError, RuntimeError, SafetensorError) as e:
        raise GuardVLAError(f"ownership key {folder} cannot be loaded: {type(e).__name__}: "
                            f"{str(e).splitlines()[0][:160] if str(e) else ''}") from None
    key = OwnershipKey(meta, p_t.eval().requires_grad_(False), h_c.eval().requires_grad_(False), folder)
    key.signer = signer
    return key
