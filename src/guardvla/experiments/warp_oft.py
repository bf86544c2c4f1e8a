"""The paper's Table 7: the parameterized warp carrier on the OFT-style model (the paper's OpenVLA-OFT, here the
compact oft-compact) instead of the steganographic residual it protects OpenVLA-OFT with in Table 2. The main job
of ``--preset paper`` (the paper's recipe, decided by WIC against tau_wic) with ``guard.carrier=warp``, as its own
run (runs/<preset>-warp; resumable stage by stage); the clean models are trained again under that run."""

from __future__ import annotations

import dataclasses
import time

from guardvla.experiments import model_rows
from guardvla.precision import machine_record
from guardvla.stages.demo import run_demo

KEEP = ("name", "role", "sr", "wic", "wic_decision", "p_value", "log10_p", "decision", "queries")


def run(cfg, carrier: str = "warp", progress: bool = True, command: str = "") -> dict:
    """The main job of ``cfg`` with ``carrier`` as the secret's carrier; returns the report."""
    t0 = time.time()
    run_cfg = dataclasses.replace(cfg, name=f"{cfg.name}-{carrier}", guard=dataclasses.replace(cfg.guard,
                                                                                              carrier=carrier))
    demo = run_demo(run_cfg, progress=progress)
    return {"benchmark": "warp_oft", "command": command, "preset": cfg.name, "run": run_cfg.name,
            "family": cfg.model.family, "carrier": carrier, "models": [{k: m.get(k) for k in KEEP}
                                                                       for m in demo["models"]],
            "tau_sr": demo.get("tau_sr"), "tau_wic": demo.get("tau_wic"), "alpha": demo.get("alpha"),
            "minutes": {"main_job": demo["timings"]["total_minutes"], "this_call": (time.time() - t0) / 60},
            "machine": machine_record()}


def table(r: dict) -> str:
    m = r["machine"]
    return "\n".join(model_rows(r["models"]) + [
        "", f"{r['family']} (preset `{r['preset']}`) with the {r['carrier']} carrier; the main job "
        f"{r['minutes']['main_job']:.1f} min on {m.get('cpu', '?')} ({m.get('cpu_capability', '?')}). "
        f"`{r['command']}`"])
