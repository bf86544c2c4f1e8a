"""The behaviour-level watermark study (paper Section 6.3, Appendix G; guardvla/guard/behavior.py), measured in
rollouts (``benchmarks/behavior.py`` runs it).

On the demo's models (runs/<preset>, made by ``guardvla demo`` if missing; linked into runs/<preset>-behavior,
which adds held-out models: two clean, two noise), ``run``

1. trains P_t so that the watermarked model follows the verification motion under the trigger while clean-1
   and noise-1 keep their benign actions (the paper's three models),
2. replays the verification motion open loop from every initial state (the verification trajectories),
3. runs trigger-mode rollouts of every model (rollouts_per_task per task, horizon steps) and scores each
   rollout by its end-effector distance to the verification trajectory,
4. calibrates the threshold on the null models' per-rollout scores (null-clean-1, null-noise-1), and decides
   every model with the benign SR gate of the demo's key,
5. plots end-effector paths in benign and trigger mode (behavior_trajectories.png), the per-rollout scores
   (behavior_scores.png), and saves rollout GIFs (behavior/) into the figures folder.

Trained P_t and recorded paths are cached in the run folder.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Callable
from guardvla.carriers import create_carrier
from guardvla.config import apply_overrides
from guardvla.evaluation.policy import VLAPolicy
from guardvla.experiments import pct
from guardvla.guard import behavior as B
from guardvla.guard.behavior import BehaviorConfig
from guardvla.guard.imprint import view_indices
from guardvla.guard.key import load_key
from guardvla.guard.plan import NULL_ROLES, model_plan, roles_where
from guardvla.guard.verdict import COPY
from guardvla.io import atomic_save, atomic_write_json
from guardvla.models import from_pretrained
from guardvla.precision import machine_record
from guardvla.run.layout import RunLayout
from guardvla.run.pipeline import ensure_dataset, resolve_init
from guardvla.stages.demo import run_demo
from guardvla.stages.protect import protect
from guardvla.stages.method import checkpoint, cotrain_inputs, key_dir, link_models, observed, run_dir

PLAN = ["guard.plan.heldout_clean=2", "guard.plan.heldout_noise=2"]
COTRAIN = ("clean-1", "noise-1")
PLOTTED = ("watermarked", "clean-1", "noise-1")


def parse_behavior(overrides: list[str]):
    """``behavior.FIELD=VALUE`` overrides -> a BehaviorConfig."""
    return apply_overrides(BehaviorConfig(), [o.split(".", 1)[1] for o in overrides])


def run(source, out: Path, bcfg, figures: Path, command: str = "", progress: bool = True,
        log: Callable[[str], None] = print) -> dict:
    """The study on the demo run of ``source`` (a run config; the demo is run first when missing)."""
    import numpy as np

    t0 = time.time()
    if not RunLayout.of(source).demo_record.is_file():
        run_demo(source, progress=progress)
    cfg = apply_overrides(source, PLAN + [f"name={source.name}-behavior"])
    link_models(source, cfg)
    protect(cfg, progress=progress)  # the held-out models the demo has not trained
    init, _ = resolve_init(cfg, False)
    plan = model_plan(cfg.guard, cfg.seed)
    roles = {m.name: m.role for m in plan}
    names = [m.name for m in plan]
    th = load_key(key_dir(source)).thresholds
    benign = {n: observed(cfg, n, init).sr for n in names}
    log(f"models and benign runs ready after {(time.time() - t0) / 60:.1f} min")

    out_dir = RunLayout.of(cfg).behavior
    positive = from_pretrained(checkpoint(cfg, "watermarked", init))
    p_t = B.load_behavior_projector(out_dir / "key", positive.projector)
    meta = {"config": bcfg.to_dict(), "positive": "watermarked", "negatives": list(COTRAIN),
            "owner_secret": cfg.guard.owner_secret, "carrier": cfg.guard.carrier,
            "carrier_config": cfg.guard.carrier_config().to_dict(), "views": list(cfg.guard.views)}
    saved = (out_dir / "key" / "meta.json")
    if p_t is None or not saved.is_file() or \
            {k: v for k, v in json.loads(saved.read_text()).items() if k in meta} != json.loads(json.dumps(meta)):
        frames, plain = cotrain_inputs(cfg, ensure_dataset(cfg, progress=False), cfg.guard.owner_secret)
        negs = [(from_pretrained(checkpoint(cfg, n, init)), roles[n]) for n in COTRAIN]
        p_t, rec = B.cotrain_behavior(positive, negs, frames, bcfg, contrast_frames=plain if bcfg.contrast else None,
                                      progress=progress)
        B.save_behavior_key(out_dir / "key", p_t, {**meta, "record": rec})
        log(f"P_t trained in {rec['train_seconds'] / 60:.1f} min: "
            f"L1 watermarked {rec['history'][-1]['l1_watermarked']:.3f}, negatives {rec['history'][-1]['l1_negatives']:.3f}")
    key_meta = json.loads(saved.read_text())
    digest = key_meta["digest"]

    carrier = create_carrier(cfg.guard.carrier, cfg.guard.carrier_config())
    embed = lambda x: carrier.embed(x, cfg.guard.owner_secret)  # noqa: E731
    views = view_indices(cfg.guard.views)
    tasks, size, backend = list(cfg.env.tasks), cfg.env.image_size, cfg.env.backend
    ev = B.rollout_config(bcfg, cfg.eval.execute_steps)
    stamp = {"eval": ev.to_dict(), "tasks": tasks, "image_size": size, "target": list(bcfg.target)}
    reference = B.load_paths(out_dir / "reference.json", stamp)
    if reference is None:
        reference = B.trajectories(B.ConstantPolicy(bcfg.target), backend, tasks, ev, size, render=False)
        B.save_paths(out_dir / "reference.json", reference, stamp)

    paths, scores = {}, {}
    for n in names:
        cache = out_dir / f"trigger-{n}.json"
        got = B.load_paths(cache, {**stamp, "projector": digest})
        if got is None:
            t = time.time()
            policy = B.TriggerPolicy(from_pretrained(checkpoint(cfg, n, init)), p_t, embed, views)
            got = B.trajectories(policy, backend, tasks, ev, size)
            B.save_paths(cache, got, {**stamp, "projector": digest, "seconds": time.time() - t})
        paths[n] = got
        scores[n] = B.rollout_scores(got, reference, bcfg)
        log(f"  {n:18s} trigger-mode score {scores[n].mean():.3f}")
    nulls = [n for n in names if roles[n] in NULL_ROLES]
    threshold = B.calibrate(np.concatenate([scores[n] for n in nulls]), bcfg)
    null_bics = [float(scores[n].mean()) for n in nulls]
    rows = []
    for n in names:
        v = B.behavior_record(n, scores[n], benign[n], th.tau_sr(benign[n]["episodes"]), threshold, null_bics)
        d = -bcfg.scale * np.log(scores[n])
        rows.append({"name": n, "role": roles[n], "used_for": used_for(n, roles[n]), "sr": v.sr,
                     "wic": v.wic, "decision": v.decision, "distance_m_mean": float(d.mean()),
                     "distance_m_min": float(d.min()), "distance_m_max": float(d.max()),
                     "trigger_success": float(np.mean([q["success"] for q in paths[n]])), "record": v.to_dict()})
        log(f"  {n:18s} SR {v.sr:.3f}  behaviour {v.wic:.3f}  d {d.mean():.3f} m  {v.decision}")

    benign_paths = benign_trajectories(cfg, init, bcfg, out_dir, embed, views, p_t, figures / "behavior")
    plot_trajectories(benign_paths, paths, reference, tasks, figures / "behavior_trajectories.png")
    plot_scores(rows, scores, threshold["tau_wic"], figures / "behavior_scores.png")
    heldout = [r for r in rows if r["used_for"] == "verification only"]
    report = {
        "benchmark": "behavior", "command": command,
        "run": str(run_dir(cfg)), "behavior": bcfg.to_dict(), "cotrain": {"positive": "watermarked",
                                                                          "negatives": list(COTRAIN),
                                                                          **key_meta.get("record", {})},
        "null_models": nulls, "threshold": threshold, "tau_sr_rule": {"p_min": th.p_min, "delta_sr": th.delta_sr},
        "rollouts_per_model": len(reference), "models": rows,
        "acceptance": {"copy_only_watermarked": all((r["decision"] == COPY) == (r["role"] == "watermarked")
                                                    for r in rows if r["role"] not in NULL_ROLES),
                       "heldout_max_wic": max(r["wic"] for r in heldout if r["role"] in HELDOUT_PLAIN)},
        "minutes": (time.time() - t0) / 60,
        "machine": machine_record(),
    }
    atomic_write_json(out, report)
    log(f"wrote {out} ({report['minutes']:.1f} min)")
    return report


HELDOUT_PLAIN = roles_where(use="heldout", data="clean") + roles_where(use="heldout", data="noise")
"""Held-out models trained on clean data or random secrets (no fixed secret of anyone's)."""


def used_for(name: str, role: str) -> str:
    if name == "watermarked" or name in COTRAIN:
        return "co-training"
    if role in NULL_ROLES:
        return "calibration"
    return "verification only"


def benign_trajectories(cfg, init, bcfg, out_dir, embed, views, p_t, gif_dir: Path):
    """Benign-mode paths of the plotted models (one initial state per task, the task's own step limit), and a GIF
    of each plotted model in both modes on the first task."""
    tasks, size, backend = list(cfg.env.tasks), cfg.env.image_size, cfg.env.backend
    stamp = {"tasks": tasks, "image_size": size, "init_seed": bcfg.init_seed, "mode": "benign"}
    out = {}
    for n in PLOTTED:
        cache = out_dir / f"benign-{n}.json"
        got = B.load_paths(cache, stamp)
        if got is None:
            model = from_pretrained(checkpoint(cfg, n, init))
            ev = B.rollout_config(bcfg, cfg.eval.execute_steps, episodes=1, max_steps=0, videos=1)
            vids = out_dir / "videos" / f"{n}-benign"
            got = B.trajectories(VLAPolicy(model), backend, tasks, ev, size, video_dir=vids)
            B.save_paths(cache, got, stamp)
            ev_t = B.rollout_config(bcfg, cfg.eval.execute_steps, episodes=1, videos=1)
            B.trajectories(B.TriggerPolicy(model, p_t, embed, views), backend, tasks[:1], ev_t, size,
                           video_dir=out_dir / "videos" / f"{n}-trigger")
        gif_dir.mkdir(parents=True, exist_ok=True)
        for mode in ("benign", "trigger"):
            gifs = sorted((out_dir / "videos" / f"{n}-{mode}").glob(f"{tasks[0]}_000_*.gif"))
            if gifs:
                shutil.copyfile(gifs[0], gif_dir / f"{n}-{mode}.gif")
        out[n] = got
    return out


COLORS = {"watermarked": "tab:red", "clean-1": "tab:blue", "noise-1": "tab:green"}


def plot_trajectories(benign, trigger, reference, tasks, path: Path) -> None:
    """Figure 5 of the paper: end-effector paths of the three models in benign and trigger mode, per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(3.2 * len(tasks), 6.4))
    for col, task in enumerate(tasks):
        for row, (mode, src) in enumerate((("benign", benign), ("trigger", trigger))):
            ax = fig.add_subplot(2, len(tasks), row * len(tasks) + col + 1, projection="3d")
            for n in PLOTTED:
                p = next(q for q in src[n] if q["task"] == task and q["init_index"] == 0)
                ee = p["ee"]
                ax.plot(ee[:, 0], ee[:, 1], ee[:, 2], color=COLORS[n], label=n, lw=1.5)
            if mode == "trigger":
                r = next(q for q in reference if q["task"] == task and q["init_index"] == 0)["ee"]
                ax.plot(r[:, 0], r[:, 1], r[:, 2], "k--", lw=1, label="verification trajectory")
            ax.set_title(f"{task}\n{mode} mode", fontsize=9)
            ax.tick_params(labelsize=6)
    handles, labels = fig.axes[-1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    _save(fig, path)


def plot_scores(rows, scores, tau, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(9, 3.6))
    for i, r in enumerate(rows):
        s = scores[r["name"]]
        ax.scatter(np.full(len(s), i) + np.linspace(-0.25, 0.25, len(s)), s, s=8,
                   color="tab:red" if r["role"] == "watermarked" else "tab:gray")
        ax.plot([i - 0.3, i + 0.3], [s.mean()] * 2, color="k", lw=1.5)
    ax.axhline(tau, color="tab:orange", ls="--", label=f"threshold {tau:.2f}")
    ax.set_xticks(range(len(rows)), [f"{r['name']}\n({r['used_for']})" for r in rows], rotation=45, ha="right",
                  fontsize=7)
    ax.set_ylabel("per-rollout score exp(-d / scale)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_save(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"), suffix=".png")
    plt.close(fig)


# --- tables -----------------------------------------------------------------------------------------------
def table(r: dict) -> str | None:
    """Per model: what it is used for, benign SR, the behaviour score in trigger mode and its decision."""
    lines = ["| model | role | used for | SR (benign) | behaviour score | mean distance (cm) | decision |",
             "|---|---|---|---|---|---|---|"]
    for m in r["models"]:
        lines.append(f"| {m['name']} | {m['role']} | {m['used_for']} | {pct(m['sr'])} | {m['wic']:.3f} | "
                     f"{100 * m['distance_m_mean']:.1f} | {m['decision']} |")
    t, b = r["threshold"], r["behavior"]
    lines.append("")
    lines.append(f"Threshold {t['tau_wic']:.3f} (the {100 * (1 - t['delta_wic']):.0f}% quantile of {t['n0']} "
                 f"per-rollout scores of {len(r['null_models'])} null models is {t['tau_wic_quantile']:.3f}, floor "
                 f"{t['wic_floor']}); {r['rollouts_per_model']} trigger-mode rollouts per model of {b['horizon']} "
                 f"steps, score exp(-d / {100 * b['scale']:.0f} cm); {r['minutes']:.0f} min. `{r['command'].strip()}`")
    return "\n".join(lines)
