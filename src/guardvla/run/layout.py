"""Every path of a run folder, defined once. ``runs/<name>/`` (``output_dir``/``name`` of the RunConfig) holds:

- ``config.json``: the resolved RunConfig; ``<variant>/``: a benign fine-tune (``guardvla train --variant``)
- ``models/<model>/``: a plan model's training folder (``final/`` when done), ``protect.json`` their record
- ``observed/<model>/``: its benign run and recorded trigger queries, ``scores-<digest>.npy`` its scores per key
- ``key/`` (``key-<label>/`` for variants, ``keys/<label>/`` for a study's keys): an ownership key
- ``verify/<tag>/``: a verification report; ``demo.json``: the main job's record
- ``attacks/``, ``calibration-attacks/``, ``cotrain-attacks/``: attacked models (a study's; the owner's innocent
  models through an attack for calibration or co-training)
- ``decoys/``, ``behavior/``, ``diagnostics.json``: what the evidence, behaviour and causal studies keep
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

ATTACK_FOLDERS = ("attacks", "calibration-attacks", "cotrain-attacks", "adversary")


@dataclass(frozen=True)
class RunLayout:
    root: Path

    @classmethod
    def of(cls, cfg: Any) -> RunLayout:
        """The layout of a RunConfig's run folder (any object with ``output_dir`` and ``name``)."""
        return cls(Path(cfg.output_dir) / cfg.name)

    @property
    def config(self) -> Path:
        return self.root / "config.json"

    def variant(self, name: str) -> Path:
        return self.root / name

    @property
    def models(self) -> Path:
        return self.root / "models"

    def model(self, name: str) -> Path:
        return self.models / name

    @property
    def protect_record(self) -> Path:
        return self.root / "protect.json"

    def observed(self, name: str) -> Path:
        return self.root / "observed" / name

    def scores(self, name: str, trigger_digest: str) -> Path:
        return self.observed(name) / f"scores-{trigger_digest}.npy"

    def key(self, label: str = "") -> Path:
        return self.root / ("key" if not label else f"key-{label}")

    def study_key(self, label: str) -> Path:
        return self.root / "keys" / label

    def verify(self, tag: str) -> Path:
        return self.root / "verify" / tag

    @property
    def demo_record(self) -> Path:
        return self.root / "demo.json"

    def attacks(self, folder: str = "attacks") -> Path:
        if folder not in ATTACK_FOLDERS:
            raise ValueError(f"attack folder {folder!r} is not one of {ATTACK_FOLDERS}")
        return self.root / folder

    @property
    def decoys(self) -> Path:
        return self.root / "decoys"

    @property
    def behavior(self) -> Path:
        return self.root / "behavior"

    @property
    def diagnostics(self) -> Path:
        return self.root / "diagnostics.json"
