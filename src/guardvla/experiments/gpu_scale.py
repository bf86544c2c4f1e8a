"""The GPU path: GuardVLA at sizes the CPU does not allow, with the card and the timings recorded
(``benchmarks/gpu_scale.py`` runs it).

``throughput``, per paper-size preset (presets.py: the three families at the paper's sizes, LoRA rank 32, bf16,
gradient checkpointing): the model built on the device, steps of its training recipe on the embedded default's
demonstrations (views resized to 224 px), co-training steps of P_t and H_c on two frozen copies, and trigger-mode
scoring; steps per second and peak memory of each. ``demo``, end to end: ``guardvla demo`` on a mid-size
oft-compact (fused DINOv2 + SigLIP at 224 px, a 1024-wide 8-layer Llama; about 190M parameters, beyond what 2 CPU
cores train) with a reduced plan and recipe, on the Meta-World suite, with the demo's own timings. ``smoke``: both
at the smoke preset's sizes (a CPU path check, not a result).
"""

from __future__ import annotations

import time

from guardvla.config import apply_overrides
from guardvla.data.loader import ChunkDataset
from guardvla.guard.trigger import Frames, cotrain, trigger_scores
from guardvla.models import create_model
from guardvla.precision import machine_record
from guardvla.run.pipeline import ensure_dataset
from guardvla.run.presets import get_preset
from guardvla.stages.demo import run_demo
from guardvla.training.augment import prepare_images
from guardvla.training.trainer import apply_lora, merge_lora

DEMO_MODEL = ["model.vision=fused-vit", "model.image_size=224", "model.patch_size=16", "model.vision_width=384",
              "model.vision_layers=6", "model.hidden_size=1024", "model.num_layers=8", "model.num_heads=16",
              "model.intermediate_size=4096", "model.projector_hidden=2048", "model.head_hidden=1024"]
DEMO_PLAN = ["guard.plan.decoy=0", "guard.plan.other_owner=", "guard.recipe.steps=300",
             "guard.recipe.precision=bf16", "guard.cotrain.steps=300", "guard.cotrain.decay_after=150",
             "guard.verify.episodes_per_task=8", "base.train.steps=1500", "train.steps=2000",
             "eval.num_workers=8", "eval.batch_envs=8"]


def device_info() -> dict:
    import torch

    info = {**machine_record(), "cuda": torch.version.cuda}
    if torch.cuda.is_available():
        p = torch.cuda.get_device_properties(0)
        info.update(device=torch.cuda.get_device_name(0), memory_gib=p.total_memory / 2**30,
                    device_count=torch.cuda.device_count())
    else:
        info["device"] = "cpu"
    return info


def _sync():
    import torch

    if torch.cuda.is_available():
        torch.cuda.synchronize()


def _peak_gib() -> float | None:
    import torch

    return torch.cuda.max_memory_allocated() / 2**30 if torch.cuda.is_available() else None


def throughput(preset: str, steps: int, smoke: bool) -> dict:
    """Train, co-train and trigger-mode timings of one preset's model on the device."""
    import copy
    import dataclasses

    import numpy as np
    import torch

    cfg = get_preset(preset)
    if smoke:
        cfg = apply_overrides(get_preset("smoke"), [f"model.family={cfg.model.family}"])
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if torch.cuda.is_available():
        torch.cuda.reset_peak_memory_stats()
    data_cfg = apply_overrides(get_preset("smoke" if smoke else "paper"), [])

    ds = ChunkDataset(ensure_dataset(data_cfg, progress=False), chunk_size=cfg.model.chunk_size)
    t0 = time.time()
    model = create_model(cfg.model, ds.corpus, ds.normalizer)
    recipe = cfg.guard.recipe
    params = sum(p.numel() for p in model.parameters())
    if recipe.gradient_checkpointing:
        model.llm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    if recipe.lora:
        apply_lora(model, recipe)
    model.to(device)
    build_s = time.time() - t0
    trainable = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=recipe.lr)
    rng = np.random.default_rng(0)
    amp = torch.autocast(device.type, dtype=torch.bfloat16, enabled=recipe.precision == "bf16")

    def batch(n: int) -> dict:
        b = ds.batch(rng.choice(len(ds), size=n, replace=False))
        b["images"] = prepare_images(model, b["images"], True, recipe.jitter, None)
        ids, mask = model.tokenizer(b.pop("instruction"), model.cfg.max_text_len)
        b.update(text_ids=ids, text_mask=mask)
        return {k: v.to(device) for k, v in b.items()}

    model.train()
    times = []
    for i in range(steps + 2):  # two warm-up steps
        b = batch(recipe.batch_size)
        _sync()
        t = time.time()
        with amp:
            loss = model.loss(b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync()
        if i >= 2:
            times.append(time.time() - t)
    train_peak = _peak_gib()

    merge_lora(model)
    model.eval().requires_grad_(False)
    other = copy.deepcopy(model)
    with torch.no_grad():
        for p in other.projector.parameters():
            p.add_(torch.randn_like(p) * 1e-3)
    raw = ds.batch(rng.choice(len(ds), size=64, replace=False))
    frames = Frames(raw["images"], raw["proprio"], list(raw["instruction"]))
    cc = dataclasses.replace(cfg.guard.cotrain, steps=max(3, steps // 3), batch_size=min(8, len(frames)), frames=64)
    t = time.time()
    p_t, h_c, rec = cotrain(model, [(other, "clean")], frames, cc, progress=False)
    cotrain_s = time.time() - t
    model.to(device)
    t = time.time()
    s = trigger_scores(model, p_t, h_c, frames)
    _sync()
    score_s = time.time() - t
    return {"preset": preset, "family": cfg.model.family, "parameters": params, "build_seconds": build_s,
            "train": {"steps": steps, "batch_size": recipe.batch_size, "lora": recipe.lora,
                      "gradient_checkpointing": recipe.gradient_checkpointing, "precision": recipe.precision,
                      "steps_per_second": len(times) / sum(times), "peak_memory_gib": train_peak,
                      "final_loss": float(loss.detach())},
            "cotrain": {"steps": cc.steps, "seconds": cotrain_s, "steps_per_second": cc.steps / max(rec["train_seconds"], 1e-9)},
            "trigger": {"queries": len(s), "queries_per_second": len(s) / score_s},
            "peak_memory_gib": _peak_gib()}


def demo(smoke: bool) -> dict:
    if smoke:
        cfg = apply_overrides(get_preset("smoke"), ["name=gpu-scale-smoke"])
    else:
        cfg = apply_overrides(get_preset("paper"), DEMO_MODEL + DEMO_PLAN + ["name=gpu-scale"])
    t = time.time()
    d = run_demo(cfg, progress=False)
    return {"overrides": [] if smoke else DEMO_MODEL + DEMO_PLAN, "minutes": (time.time() - t) / 60,
            "timings": d.get("timings"), "tau_sr": d["tau_sr"], "tau_wic": d["tau_wic"],
            "models": [{k: m[k] for k in ("name", "role", "sr", "wic", "decision")} for m in d["models"]]}
