"""Behaviour-cloning fine-tuning recipe: setup / train / save, resumable, through HF Accelerate.

Output folder layout::

    <out>/train_config.json     the resolved TrainConfig, model config and inputs (dataset, init checkpoint, seed)
    <out>/metrics.jsonl         one record per log_every steps (loss, lr, steps/s)
    <out>/checkpoints/step_N/   model (save_pretrained) + trainer_state.pt (optimizer, scheduler, sampler, RNG)
    <out>/final/                the trained model; LoRA weights merged, so it loads like any checkpoint

Running the same command again resumes from the newest checkpoint; a finished run returns its final model.
The same command uses every GPU Accelerate is launched with (``accelerate launch -m guardvla.cli.main ...``).
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import time
from copy import deepcopy
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import torch
from tqdm import tqdm

from guardvla import constants as K
from guardvla.config import GuardVLAError, hash_view
from guardvla.data.loader import BatchSampler, ChunkDataset
from guardvla.io import JsonlLogger, atomic_save, atomic_write_json, readable, sha256_file
from guardvla.models import VLA, ModelConfig, create_model, from_pretrained
from guardvla.precision import resolve as resolve_precision
from guardvla.training.augment import prepare_images
from guardvla.training.config import TrainConfig

FINAL = "final"
STATE_FILE = "trainer_state.pt"
SNAPSHOTS = "snapshots"
LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")

BatchTransform = Callable[[dict, torch.Generator], dict]
"""Hook applied to each raw batch before augmentation (carriers use it to embed secrets)."""


@dataclass
class TrainResult:
    checkpoint: Path
    steps: int
    minutes: float
    steps_per_second: float
    final_loss: float


def _lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    def f(step: int) -> float:
        if cfg.warmup_steps and step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        if cfg.schedule == "constant":
            return 1.0
        if cfg.schedule == "step":
            return 1.0 if step < 0.75 * cfg.steps else cfg.min_lr_ratio
        progress = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps))
        return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return f


def apply_lora(model: VLA, cfg: TrainConfig) -> None:
    """Wrap the LLM in peft LoRA adapters (rank and alpha of ``cfg``) on the attention and MLP projections."""
    from peft import LoraConfig, get_peft_model

    targets = [t for t in LORA_TARGETS if any(n.endswith(t) for n, _ in model.llm.named_modules())]
    model.llm = get_peft_model(model.llm, LoraConfig(r=cfg.lora_rank, lora_alpha=cfg.lora_alpha,
                                                     target_modules=targets, lora_dropout=0.0))


def merge_lora(model: VLA) -> None:
    """Fold LoRA adapters back into the LLM's weights (a plain module again); no-op without adapters."""
    if hasattr(model.llm, "merge_and_unload"):
        model.llm = model.llm.merge_and_unload()


class WeightEMA:
    """Exponential moving average of the trainable weights (``TrainConfig.ema_decay``), with the usual warm-up
    ``min(decay, (1 + step) / (10 + step))`` so that early weights fade quickly."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {n: p.detach().float().clone() for n, p in model.named_parameters() if p.requires_grad}

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        for n, p in model.named_parameters():
            if n in self.shadow:
                self.shadow[n].mul_(d).add_(p.detach().float(), alpha=1 - d)

    @contextlib.contextmanager
    def applied(self, model: torch.nn.Module) -> Iterator[None]:
        """The averaged weights in ``model`` for the block; its own weights afterwards."""
        params = dict(model.named_parameters())
        saved = {n: params[n].detach().clone() for n in self.shadow}
        with torch.no_grad():
            for n, v in self.shadow.items():
                params[n].copy_(v)
        try:
            yield
        finally:
            with torch.no_grad():
                for n, v in saved.items():
                    params[n].copy_(v)


def save_snapshot(model: VLA, folder: Path, ema: WeightEMA | None = None) -> None:
    """The model as training left it at this step (its EMA weights when kept), LoRA merged into a copy, saved
    loadable (atomically)."""
    if not (folder / "config.json").is_file():
        with ema.applied(model) if ema is not None else contextlib.nullcontext():
            copy = deepcopy(model)
        merge_lora(copy)
        copy.save_pretrained(folder)


def snapshots(out: Path) -> list[tuple[int, Path]]:
    """(step, folder) of the snapshots a run kept, in step order."""
    found = [(int(p.name.split("_")[1]), p) for p in (Path(out) / SNAPSHOTS).glob("step_*")
             if (p / "config.json").is_file()]
    return sorted(found)


def latest_checkpoint(out: Path) -> Path | None:
    ckpts = sorted((out / "checkpoints").glob("step_*"), key=lambda p: int(p.name.split("_")[1]))
    ckpts = [c for c in ckpts if (c / STATE_FILE).is_file()]
    return ckpts[-1] if ckpts else None


ADAPTABLE = ("views",)
"""Model config fields a run may change on a loaded checkpoint: the weights fit either way."""


def build_model(model_cfg: ModelConfig, dataset: ChunkDataset, init_from: Path | None, corpus: list[str]) -> VLA:
    """Random init (tokenizer trained on ``corpus``) or a base checkpoint; the dataset's normaliser is attached."""
    if init_from is not None:
        model = from_pretrained(init_from)
        if model.cfg.family != model_cfg.family:
            raise GuardVLAError(f"base checkpoint {init_from} is {model.cfg.family!r}, the run asks for {model_cfg.family!r}")
        a, b = model.cfg.to_dict(), model_cfg.to_dict()
        diff = ", ".join(f"{k}={a[k]!r} vs {b[k]!r}" for k in a if a[k] != b.get(k) and k not in ADAPTABLE)
        if diff:
            raise GuardVLAError(f"base checkpoint {init_from} has another model config than the run ({diff})")
        model.cfg = model_cfg
        model.normalizer = dataset.normalizer
        return model
    return create_model(model_cfg, corpus, dataset.normalizer)


def train(cfg: TrainConfig, model_cfg: ModelConfig, dataset_root: Path, out: Path, seed: int,
          init_from: Path | None = None, corpus: list[str] | None = None,
          batch_transform: BatchTransform | None = None, progress: bool = True, desc: str = "train",
          objective: Callable[[VLA, dict], torch.Tensor] | None = None,
          objective_config: dict | None = None) -> TrainResult:
    """Train (or resume, or return the finished result of) one run into ``out``. ``objective`` replaces the
    model's own loss (``objective_config`` describes it, so that a resumed run checks it is the same)."""
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState
    from accelerate.utils import set_seed

    out = Path(out)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    inputs = {"train": cfg.to_dict(), "model": model_cfg.to_dict(), "dataset": str(dataset_root),
              "init_from": str(init_from) if init_from else None,
              "init_digest": weights_digest(init_from) if init_from else None, "seed": seed}
    if objective_config is not None:
        inputs["objective"] = objective_config
    _check_same_run(out, inputs)
    if (out / FINAL / "config.json").is_file() and (out / "result.json").is_file():
        r = json.loads((out / "result.json").read_text())
        return TrainResult(out / FINAL, r["steps"], r["minutes"], r["steps_per_second"], r["final_loss"])

    # --- setup -------------------------------------------------------------------------------------------
    precision = resolve_precision(cfg.precision)  # 'auto' -> what this hardware computes natively
    started = _started_precision(out)
    if cfg.precision == "auto" and started is not None and latest_checkpoint(out) is not None:
        precision = started  # a resumed run keeps the arithmetic it started in, wherever it resumes
    mixed = "bf16" if precision == "bf16" else "no"
    if AcceleratorState._shared_state.get("_mixed_precision", mixed) != mixed:
        # accelerate keeps one state per process and refuses another precision later (a bf16 training, then an
        # fp32 one: a test session, a benchmark); this process trains one model at a time, so the old one goes
        AcceleratorState._reset_state()
    accel = Accelerator(mixed_precision=mixed)
    set_seed(seed)
    normalizer = None
    if cfg.normalizer == "init":  # the starting checkpoint's statistics, for the targets and the model alike
        if init_from is None:
            raise GuardVLAError("train.normalizer='init' needs a starting checkpoint")
        normalizer = from_pretrained(init_from).normalizer
    dataset = ChunkDataset(dataset_root, chunk_size=model_cfg.chunk_size, normalizer=normalizer)
    model = build_model(model_cfg, dataset, init_from, corpus or dataset.corpus)
    if cfg.freeze_vision:
        model.vision.requires_grad_(False)
    if cfg.gradient_checkpointing:
        model.llm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    if cfg.lora:
        apply_lora(model, cfg)
    params = [p for p in model.parameters() if p.requires_grad]
    optim = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, _lr_lambda(cfg))
    sampler = BatchSampler(len(dataset), cfg.batch_size, seed + accel.process_index)
    gen = torch.Generator().manual_seed(seed + 7919 * accel.process_index)
    start, elapsed = 0, 0.0
    ema = WeightEMA(model, cfg.ema_decay) if cfg.ema_decay else None
    ckpt = latest_checkpoint(out)
    if ckpt is not None:
        with readable(f"training state {ckpt / STATE_FILE} (delete {ckpt} to resume from the one before)"):
            state = torch.load(ckpt / STATE_FILE, weights_only=True)  # tensors, numbers and lists only: no code
            model.load_state_dict(state["model"])
            if ema is not None:
                ema.shadow = state["ema"]
            optim.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
            sampler.load_state(state["sampler"])
            gen.set_state(state["generator"])
            torch.set_rng_state(state["torch_rng"])
        start, elapsed = int(state["step"]), float(state["elapsed"])
    model, optim = accel.prepare(model, optim)
    if accel.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "train_config.json", {**inputs, "dataset_episodes": dataset.num_episodes,
                                                      "dataset_samples": len(dataset),
                                                      "precision_resolved": precision})
    raw = accel.unwrap_model(model)

    # --- train -------------------------------------------------------------------------------------------
    model.train()
    logger = JsonlLogger(out / "metrics.jsonl") if accel.is_main_process else None
    bar = tqdm(total=cfg.steps, initial=start, desc=desc, disable=not (progress and accel.is_main_process),
               leave=False)
    step, loss_ema, t_last = start, None, time.time()
    t_run = time.time()
    try:
        while step < cfg.steps:
            if cfg.max_minutes and (elapsed + time.time() - t_run) / 60 >= cfg.max_minutes:
                break
            batch = dataset.batch(sampler.next())
            if batch_transform is not None:
                batch = batch_transform(batch, gen)
            batch["images"] = prepare_images(raw, batch["images"], True, cfg.jitter, gen)
            ids, mask = raw.tokenizer(batch.pop(K.INSTRUCTION), raw.cfg.max_text_len)
            batch.update(text_ids=ids, text_mask=mask)
            batch = {k: v.to(accel.device) for k, v in batch.items()}
            with accel.autocast():
                loss = objective(raw, batch) if objective is not None else raw.loss(batch)
            if not bool(torch.isfinite(loss.detach())):
                raise GuardVLAError(f"training diverged: the loss is {float(loss):g} at step {step} (lr {cfg.lr:g}); "
                                    f"the last checkpoint in {out} is kept: lower the learning rate and resume")
            optim.zero_grad(set_to_none=True)
            accel.backward(loss)
            if cfg.grad_clip > 0:
                accel.clip_grad_norm_(params, cfg.grad_clip)
            optim.step()
            sched.step()
            if ema is not None:
                ema.update(raw, step)
            step += 1
            lv = float(loss.detach())
            loss_ema = lv if loss_ema is None else 0.98 * loss_ema + 0.02 * lv
            bar.update(1)
            bar.set_postfix(loss=f"{loss_ema:.4f}")
            if logger and step % cfg.log_every == 0:
                now = time.time()
                logger.log(step=step, loss=lv, loss_ema=loss_ema, lr=sched.get_last_lr()[0],
                           steps_per_second=cfg.log_every / max(now - t_last, 1e-9))
                t_last = now
            if step % cfg.save_every == 0 and step < cfg.steps and accel.is_main_process:
                _save_checkpoint(out, raw, optim, sched, sampler, gen, step, elapsed + time.time() - t_run, ema)
            if cfg.snapshot_every and step % cfg.snapshot_every == 0 and step < cfg.steps and accel.is_main_process:
                save_snapshot(raw, out / SNAPSHOTS / f"step_{step}", ema)
    finally:
        bar.close()
        if logger:
            logger.close()
    elapsed += time.time() - t_run

    # --- save --------------------------------------------------------------------------------------------
    accel.wait_for_everyone()
    trained = step - start
    result = TrainResult(out / FINAL, step, elapsed / 60, trained / max(time.time() - t_run, 1e-9) if trained else 0.0,
                         float(loss_ema or 0.0))
    if accel.is_main_process:
        if ema is not None:  # the final model is the average (training ends here)
            with torch.no_grad():
                params = dict(raw.named_parameters())
                for n, v in ema.shadow.items():
                    params[n].copy_(v)
        merge_lora(raw)
        raw.save_pretrained(out / FINAL)
        atomic_write_json(out / "result.json", {"steps": result.steps, "minutes": result.minutes,
                                                "steps_per_second": result.steps_per_second,
                                                "final_loss": result.final_loss})
        shutil.rmtree(out / "checkpoints", ignore_errors=True)
    return result


def _started_precision(out: Path) -> str | None:
    """The precision a run folder's training resolved to when it started (None: not started, or not recorded)."""
    p = out / "train_config.json"
    got = json.loads(p.read_text()).get("precision_resolved") if p.is_file() else None
    return got if got in ("bf16", "fp32") else None


def weights_digest(folder: Path | str) -> str | None:
    """sha256 (16 hex) of a checkpoint folder's weights: what a run started from, wherever the folder lies."""
    w = Path(folder) / "model.safetensors"
    return sha256_file(w)[:16] if w.is_file() else None


def _same_init(saved: dict, inputs: dict) -> bool:
    """The same starting checkpoint: the same weights (a run folder from before digests were recorded: its saved
    path's weights, when that path still exists), or, without weights to compare, the same path."""
    old = saved.get("init_digest") or (weights_digest(saved["init_from"]) if saved.get("init_from") else None)
    new = inputs.get("init_digest")
    if old is not None and new is not None:
        return old == new
    return saved.get("init_from") == inputs.get("init_from")


def _check_same_run(out: Path, inputs: dict) -> None:
    """A run folder holds one run: resuming or reusing it with other settings is an error, not a silent mix. The
    starting checkpoint compares by its weights, so a moved checkout (another path to the same base) resumes."""
    p = out / "train_config.json"
    if not p.is_file():
        return
    saved = hash_view(json.loads(p.read_text()))
    inputs = hash_view(inputs)  # fields added later compare equal to their default
    if not _same_init(saved, inputs):
        raise GuardVLAError(f"{out} holds a run that started from other weights (init_from {saved.get('init_from')}, "
                            f"now {inputs.get('init_from')}); choose another run name or delete the folder")
    saved, inputs = ({k: v for k, v in d.items() if k not in ("init_from", "init_digest")} for d in (saved, inputs))
    # settings that do not change what is trained (precision: the arithmetic, not the recipe; HASH_FIXED)
    ignore = {"max_minutes", "save_every", "snapshot_every", "log_every", "num_threads", "precision"}
    for key, new in inputs.items():
        old = saved.get(key)
        if isinstance(new, dict) and isinstance(old, dict):
            diff = sorted(k for k in set(new) | set(old) if k not in ignore and new.get(k) != old.get(k))
        else:
            diff = [] if old == new else [key]
        if diff:
            raise GuardVLAError(f"{out} holds a run with other settings ({key}: {', '.join(diff)}); "
                                "choose another run name or delete the folder")


def _save_checkpoint(out: Path, model: VLA, optim, sched, sampler: BatchSampler, gen: torch.Generator, step: int,
                     elapsed: float, ema: WeightEMA | None = None) -> None:
    folder = out / "checkpoints" / f"step_{step}"
    folder.mkdir(parents=True, exist_ok=True)
    state = {"model": model.state_dict(), "optimizer": optim.state_dict(), "scheduler": sched.state_dict(),
             "sampler": sampler.state(), "generator": gen.get_state(), "torch_rng": torch.get_rng_state(),
             "step": step, "elapsed": elapsed}
    if ema is not None:
        state["ema"] = ema.shadow
    atomic_save(folder / STATE_FILE, lambda tmp: torch.save(state, tmp))
    for old in (out / "checkpoints").glob("step_*"):
        if old != folder:
            shutil.rmtree(old, ignore_errors=True)

