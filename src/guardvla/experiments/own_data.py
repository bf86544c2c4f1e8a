"""The whole method on a user's own LeRobot data set (``benchmarks/own_data.py`` runs it).

A user's demonstrations arrive as a LeRobot data set; here the preset's own expert demonstrations stand in for
them, written as one (``guardvla data-export``: v3.0 with AV1 video by default, the layout and codec LeRobot
writes) and imported back (``guardvla data-import``: decoded with PyAV, tasks named by instruction after the
env's). The preset's main job then runs on the imported data (``data.path``): every model of the plan trained on
it, the key co-trained and calibrated on it, every model verified. The report holds each stage's minutes, every
model's decision with its exact p-value, how far the imported frames are from the originals (video is lossy) and
the machine.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from guardvla import constants as K
from guardvla.data import format as F
from guardvla.data.lerobot import env_task_names, import_lerobot
from guardvla.data.lerobot_export import export_lerobot
from guardvla.experiments import model_rows
from guardvla.precision import machine_record
from guardvla.run.pipeline import ensure_dataset
from guardvla.stages.demo import run_demo


def frame_error(a: Path, b: Path) -> float:
    """Mean absolute difference (0-255) between the two datasets' third-person frames, episode by episode."""
    diffs = [np.abs(F.read_episode(x)[K.THIRD_PERSON].astype(np.int16) - F.read_episode(y)[K.THIRD_PERSON]).mean()
             for x, y in zip(F.list_episodes(a), F.list_episodes(b))]
    return float(np.mean(diffs))


def run(cfg, work: Path, version: str = "v3.0", codec: str = "libsvtav1", progress: bool = True,
        command: str = "") -> dict:
    """The report (see the module's docstring); ``work`` receives the LeRobot data set and its import."""
    t0 = time.time()
    source = ensure_dataset(cfg, progress=progress)
    t1 = time.time()
    lerobot = export_lerobot(source, work / f"lerobot-{version}", version, video=True, codec=codec) \
        if not (work / f"lerobot-{version}" / "meta" / "info.json").is_file() else work / f"lerobot-{version}"
    t2 = time.time()
    imported = import_lerobot(lerobot, work / "imported", image_size=cfg.env.image_size, backend=cfg.env.backend,
                              task_names=env_task_names(cfg.env.backend, cfg.env.tasks), task_order=cfg.env.tasks)
    t3 = time.time()
    run_cfg = dataclasses.replace(cfg, name=f"{cfg.name}-own-data",
                                  data=dataclasses.replace(cfg.data, path=str(imported)))
    demo = run_demo(run_cfg, progress=progress)
    keep = ("name", "role", "sr", "p_value", "log10_p", "wic", "wic_decision", "decision", "queries")
    return {"benchmark": "own_data", "command": command, "preset": cfg.name, "run": run_cfg.name,
            "lerobot_version": version, "codec": codec, "episodes": len(F.list_episodes(imported)),
            "frame_error": frame_error(source, imported), "dataset": str(imported),
            "minutes": {"demonstrations": (t1 - t0) / 60, "export": (t2 - t1) / 60, "import": (t3 - t2) / 60,
                        "main_job": demo["timings"]["total_minutes"], "total": (time.time() - t0) / 60},
            "models": [{k: m.get(k) for k in keep} for m in demo["models"]], "tau_sr": demo["tau_sr"],
            "alpha": demo.get("alpha"), "machine": machine_record()}


def table(r: dict) -> str:
    lines = model_rows(r["models"])
    m = r["machine"]
    lines += ["", f"Preset `{r['preset']}` on its demonstrations written as a LeRobot {r['lerobot_version']} data set "
              f"({r['codec']} video, {r['episodes']} episodes) and imported back (mean frame difference "
              f"{r['frame_error']:.2f} of 255); export {r['minutes']['export']:.1f} min, import "
              f"{r['minutes']['import']:.1f} min, the main job on the import {r['minutes']['main_job']:.1f} min "
              f"on {m.get('cpu', '?')} ({m.get('cpu_capability', '?')}, {m.get('auto_precision', '?')}). "
              f"`{r['command']}`"]
    return "\n".join(lines)
