"""The ownership key: everything the owner needs to verify a suspect, in one folder with checksums.

    <key>/key.json                   secret, carrier config, views, co-training config, thresholds, the
                                     reference (null) WICs, the protected model's architecture fingerprint
    <key>/trigger_projector.safetensors
    <key>/classifier_head.safetensors
    <key>/checksums.json             sha256 of the three files above

``load_key`` refuses a key whose files were changed, and ``check_compatible`` a suspect whose interface (the
shapes the swap needs) differs from the protected model's.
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

from guardvla.config import GuardVLAError
from guardvla.io import sha256_file
from guardvla.guard.config import CotrainConfig
from guardvla.guard.trigger import ClassifierHead, new_trigger_modules
from guardvla.models import VLA

FORMAT = "guardvla-key/1"
FILES = ("key.json", "trigger_projector.safetensors", "classifier_head.safetensors")


def suite_id(env, views: int | None = None) -> str:
    """Names a verification condition in a key's thresholds: a suite (an EnvConfig's backend and tasks) and, when
    the suspect reads another number of camera views than the protected model (``views``), that number."""
    suite = f"{env.backend}:{','.join(env.tasks)}"
    return suite if views is None else f"{suite}|views={views}"


def base_suite(condition: str) -> str:
    """The suite of a verification condition (suite_id), without its views part."""
    return condition.split("|")[0]


def architecture(model: VLA) -> dict[str, Any]:
    """What a suspect must share with the protected model for P_t and H_c to plug in."""
    return {"family": model.family, "vision_out_dim": int(model.vision.out_dim),
            "hidden_size": int(model.cfg.hidden_size), "num_layers": int(model.cfg.num_layers),
            "projector_hidden": int(model.cfg.projector_hidden), "image_size": int(model.cfg.image_size),
            "vision": model.cfg.vision, "vision_grid": int(model.cfg.vision_grid)}


@dataclass
class OwnershipKey:
    meta: dict[str, Any]
    projector: nn.Module
    head: ClassifierHead
    path: Path | None = None
    reused: bool = False
    """Set by cotrain_key when it returned the key already trained from the same inputs (not saved)."""

    @property
    def thresholds(self) -> dict[str, Any]:
        """The thresholds of the suite the key was calibrated on first (its ``suite`` field)."""
        return self.meta["thresholds"]

    def thresholds_for(self, suite: str) -> dict[str, Any]:
        """The thresholds calibrated for ``suite`` (see suite_id) when the key has them, else those of its suite
        without the views condition, else the first ones: per-query scores depend on the scenes and on what the
        model reads, so a threshold holds where its null models ran."""
        own = self.meta.get("suite_thresholds", {})
        return own.get(suite) or own.get(base_suite(suite), self.thresholds)

    @property
    def evidence(self):
        """The exact test's section (guard/evidence.EvidenceKey), or None for a key without one (the paper's
        recipe, keyless imprints): such keys decide by WIC against tau_wic."""
        from guardvla.guard.evidence import EvidenceKey

        spec = self.meta.get("evidence")
        return EvidenceKey(spec) if spec else None

    @property
    def cotrain(self) -> CotrainConfig:
        return CotrainConfig.from_dict(self.meta["cotrain"])

    def carrier(self):
        from guardvla.carriers import carrier_from_record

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

    def check_compatible(self, model: VLA | dict[str, Any]) -> None:
        """``model``: a loaded suspect or its architecture record (a remote suspect's ``info``)."""
        want, got = self.meta["architecture"], model if isinstance(model, dict) else architecture(model)
        diff = [f"{k}={got.get(k)!r} (key: {v!r})" for k, v in want.items() if got.get(k) != v]
        if diff:
            raise GuardVLAError(f"the suspect does not fit this key's trigger modules: {', '.join(diff)}")

    def save(self, folder: str | Path) -> Path:
        """Write the key atomically (a temporary folder renamed into place)."""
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
            tmp.chmod(0o755)
            if folder.exists():
                shutil.rmtree(folder)
            tmp.rename(folder)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.path = folder
        return folder


def load_key(folder: str | Path) -> OwnershipKey:
    from safetensors.torch import load_file

    folder = Path(folder)
    if not (folder / "checksums.json").is_file():
        raise GuardVLAError(f"no ownership key at {folder} (expected checksums.json and {', '.join(FILES)})")
    sums = json.loads((folder / "checksums.json").read_text())
    for f in FILES:
        if not (folder / f).is_file():
            raise GuardVLAError(f"ownership key {folder} is incomplete: {f} is missing")
        if sums.get(f) != sha256_file(folder / f):
            raise GuardVLAError(f"ownership key {folder} was modified: {f} does not match its checksum")
    meta = json.loads((folder / "key.json").read_text())
    if meta.pop("format", None) != FORMAT:
        raise GuardVLAError(f"ownership key {folder} has an unknown format (expected {FORMAT})")
    arch = meta["architecture"]
    p_t, h_c = new_trigger_modules(arch["vision_out_dim"], arch["projector_hidden"], arch["hidden_size"],
                                   CotrainConfig.from_dict(meta["cotrain"]))
    p_t.load_state_dict(load_file(str(folder / "trigger_projector.safetensors")))
    h_c.load_state_dict(load_file(str(folder / "classifier_head.safetensors")))
    return OwnershipKey(meta, p_t.eval().requires_grad_(False), h_c.eval().requires_grad_(False), folder)
