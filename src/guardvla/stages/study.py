"""Co-training studies on a finished run: train (P_t, H_c) with another co-training config and score models on
the trigger queries their verification recorded, without writing a key (benchmarks/ablation.py,
benchmarks/sensitivity.py).

``StudyContext`` loads, once, the run's positive and negatives (as the demo co-trains them), the co-training
frames, and every model to score with its recorded queries prepared as ``guardvla verify`` prepares them (the
run's key gives the carrier, secret and trigger input). ``cotrain_and_score`` runs one configuration.

Trainings are bitwise reproducible on one machine, not across machines, so a study's results file records with
each run the digest of the models it co-trained and scored (``models_digest``); a resumed study re-runs what was
measured on other models (``held``) and keeps the earlier runs aside under ``earlier_models``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import time
from pathlib import Path
from dataclasses import dataclass
from typing import Any, Sequence

from guardvla.runconfig import RunConfig
from guardvla.runconfig.guard import CotrainConfig
from guardvla.guard.key import load_key
from guardvla.guard.plan import model_plan
from guardvla.guard.trigger import Frames, cotrain, trigger_scores
from guardvla.guard.verify import query_frames
from guardvla.io import weights_identity
from guardvla.models import VLA, from_pretrained
from guardvla.precision import machine_record
from guardvla.run.layout import RunLayout
from guardvla.run.ownership import resolve_secrets
from guardvla.run.pipeline import ensure_dataset, resolve_init
from guardvla.stages.demo import cotrain_negatives, run_demo
from guardvla.stages.method import checkpoint, cotrain_inputs, key_dir, observed, run_dir, spec


@dataclass
class StudyContext:
    cfg: RunConfig
    positive: VLA
    negatives: list[tuple[VLA, str]]
    negative_names: list[str]
    frames: Frames
    plain: Frames
    suspects: dict[str, VLA]
    queries: dict[str, Frames]
    roles: dict[str, str]
    models_digest: str
    """The weights of the positive, the negatives and the scored models (their files' sha256)."""


def models_digest(cfg: RunConfig, names: Sequence[str], init: Path | None) -> str:
    """Identifies the run's models ``names`` by the content of their weight files."""
    import hashlib

    what = [[n, weights_identity(checkpoint(cfg, n, init))] for n in dict.fromkeys(names)]
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


def run_models_digest(cfg: RunConfig, scored: Sequence[str]) -> str | None:
    """``models_digest`` of the demo run's models as ``study_context`` would load them, without loading them;
    None while the run has no demo yet."""

    if not RunLayout.of(cfg).demo_record.is_file():
        return None
    init, _ = resolve_init(cfg, False)
    return models_digest(cfg, ["watermarked", *cotrain_negatives(cfg), *scored], init)


def held(report: dict[str, Any], tag: str, digest: str | None) -> bool:
    """Whether the report holds run ``tag`` measured on the models of ``digest`` (``models_digest``); one
    measured on other models (another training, e.g. on another machine) is moved to
    ``earlier_models[digest]`` and must be re-run."""
    r = report["runs"].get(tag)
    if r is None or digest is None:
        return False
    if r.get("models") == digest:
        return True
    report.setdefault("earlier_models", {}).setdefault(r.get("models", "unrecorded"), {})[tag] = \
        report["runs"].pop(tag)
    return False


def study_context(cfg: RunConfig, scored: Sequence[str], progress: bool = True) -> StudyContext:
    """The demo run's models (run with ``guardvla demo`` first if missing)."""

    cfg = resolve_secrets(cfg)
    if not RunLayout.of(cfg).demo_record.is_file():
        run_demo(cfg, progress=progress)
    init, _ = resolve_init(cfg, False)
    key = load_key(key_dir(cfg))
    names = cotrain_negatives(cfg)
    frames, plain = cotrain_inputs(cfg, ensure_dataset(cfg, progress=False), cfg.guard.owner_secret)
    suspects = {n: from_pretrained(checkpoint(cfg, n, init)) for n in scored}
    return StudyContext(
        cfg=cfg, positive=from_pretrained(checkpoint(cfg, "watermarked", init)),
        negatives=[(from_pretrained(checkpoint(cfg, n, init)), "clean" if spec(cfg, n).mode == "clean" else "noise")
                   for n in names],
        negative_names=names, frames=frames, plain=plain, suspects=suspects,
        queries={n: query_frames(suspects[n], observed(cfg, n, init), key, cfg.guard.cotrain.trigger_input)
                 for n in scored},  # as the study's modules are co-trained: with the secret or without
        roles={m.name: m.role for m in model_plan(cfg.guard, cfg.seed)},
        models_digest=models_digest(cfg, ["watermarked", *names, *scored], init))


def cotrain_and_score(ctx: StudyContext, progress: bool = False, **changes: Any) -> dict[str, Any]:
    """Co-train with the run's co-training config with ``changes`` applied; WIC of every scored model."""
    cc: CotrainConfig = dataclasses.replace(ctx.cfg.guard.cotrain, **changes)
    t = time.time()
    p_t, h_c, _ = cotrain(ctx.positive, ctx.negatives, ctx.frames, cc, progress=progress,
                          contrast_frames=ctx.plain if cc.contrast else None)
    seconds = time.time() - t
    params = sum(x.numel() for m in (p_t, h_c) if m is not None for x in m.parameters())
    wic = {n: float(trigger_scores(m, p_t, h_c, ctx.queries[n], module=cc.trigger_module).mean())
           for n, m in ctx.suspects.items()}
    return {"changes": changes, "trainable_params": params, "cotrain_seconds": seconds, "wic": wic}


def add_study_args(p: argparse.ArgumentParser, out: Path) -> None:
    """The options every study benchmark takes (the run as ``guardvla`` resolves it, seeds, output); the studies
    measure the paper's recipe (preset 'paper') unless told otherwise."""
    p.add_argument("--preset", default="paper")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--name", default=None)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--out", default=str(out))
    p.add_argument("--no-progress", action="store_true")


def open_report(path: str | Path, benchmark: str, argv: Sequence[str], ctx: StudyContext) -> dict[str, Any]:
    """The results file so far (studies resume from it), with this call's command and context recorded."""

    path = Path(path)
    report = json.loads(path.read_text()) if path.is_file() else {}
    report.update(benchmark=benchmark, command=f"python benchmarks/{benchmark}.py " + shlex.join(argv),
                  run=str(run_dir(ctx.cfg)), positive="watermarked", negatives=ctx.negative_names,
                  cotrain=ctx.cfg.guard.cotrain.to_dict(),
                  machine=machine_record())
    report.setdefault("runs", {})
    return report
