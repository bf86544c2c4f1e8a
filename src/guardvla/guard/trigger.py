"""Phase II: the trigger projector P_t and classifier head H_c, co-trained on frozen models (Algorithm 1).

Every co-training model keeps its own V and L frozen. For a batch of training frames x with instructions i:
``v_m = P_t(V_m(x))`` and ``p_m = sigmoid(H_c(L_m(i, v_m)))`` for each model m. The loss is

    L_cls = BCE(p_w, 1) + 2 * mean_n BCE(p_n, 0)           (the paper's sum when there is one clean, one noise model)
    L_tri = mean over (anchor a = a clean model, positive n = any other negative) of [d(v_a, v_n) - d(v_a, v_w) + alpha]_+
    L     = L_cls + lambda L_tri   (lam_on='triplet', Eq. 9)   or   lambda L_cls + L_tri   (lam_on='cls', Appendix C)

with d the Euclidean distance of L2-normalised (flattened) visual tokens. V's outputs do not depend on P_t, so
they are computed once per model for a fixed set of frames (centre crop, as in benign inference).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from guardvla import constants as K
from guardvla.runconfig.guard import CotrainConfig
from guardvla.data.loader import ChunkDataset
from guardvla.models import VLA, LLMOutput
from guardvla.models.vision import mlp
from guardvla.precision import autocast, resolve as resolve_precision
from guardvla.training.augment import prepare_images


class ClassifierHead(nn.Module):
    """H_c: the last hidden states of L, pooled over a segment, to one logit per sample."""

    def __init__(self, hidden_size: int, head_hidden: int, pool: str):
        super().__init__()
        self.pool = pool
        self.net = nn.Sequential(nn.LayerNorm(hidden_size), nn.Linear(hidden_size, head_hidden), nn.GELU(),
                                 nn.Linear(head_hidden, 1))

    def forward(self, out: LLMOutput) -> torch.Tensor:
        return self.net(pooled(out, self.pool)).squeeze(-1)


def pooled(out: LLMOutput, pool: str) -> torch.Tensor:
    """What H_c reads: L's last hidden states, averaged over the attended tokens ('mean') or a segment."""
    h = out.last.float()
    if pool == "mean":
        m = out.attention_mask.to(h.dtype).unsqueeze(-1)
        return (h * m).sum(1) / m.sum(1).clamp_min(1.0)
    return h[:, out.segments[pool]].mean(1)


def new_trigger_modules(vision_dim: int, projector_hidden: int, hidden_size: int,
                        cfg: CotrainConfig) -> tuple[nn.Module, ClassifierHead]:
    """A fresh P_t with the benign projector's shape and a fresh H_c."""
    return mlp(vision_dim, projector_hidden, hidden_size), ClassifierHead(hidden_size, cfg.head_hidden, cfg.pool)


def build_trigger_modules(model: VLA, cfg: CotrainConfig) -> tuple[nn.Module | None, ClassifierHead]:
    """P_t starts as a copy of ``model``'s projector (init_projector='watermarked') or fresh; H_c is fresh. With
    trigger_module='featurizer' the first module is a trigger copy of ``model``'s V instead, with 'head' None."""
    p_t, h_c = new_trigger_modules(model.vision.out_dim, model.cfg.projector_hidden, model.cfg.hidden_size, cfg)
    if cfg.trigger_module == "head":
        return None, h_c
    if cfg.trigger_module == "featurizer":
        return copy.deepcopy(model.vision).float(), h_c
    if cfg.init_projector == "watermarked":
        p_t = copy.deepcopy(model.projector).float()
    return p_t, h_c


def swap_kwargs(module: str, p_t: nn.Module | None, h_c: nn.Module) -> dict[str, nn.Module]:
    """What ``VLA.swapped`` replaces in trigger mode for each trigger_module."""
    return {"projector": {"projector": p_t, "head": h_c}, "head": {"head": h_c},
            "featurizer": {"vision": p_t, "head": h_c}}[module]


@dataclass
class Frames:
    """Observations for trigger queries: uint8 images (F, NV, 3, H, W), normalised proprio, instructions."""

    images: torch.Tensor
    proprio: torch.Tensor
    instructions: list[str]

    def __len__(self) -> int:
        return len(self.instructions)

    def take(self, idx: np.ndarray | slice) -> "Frames":
        ins = [self.instructions[i] for i in np.arange(len(self))[idx]]
        return Frames(self.images[idx], self.proprio[idx], ins)


def text_batch(model: VLA, frames: Frames) -> dict[str, torch.Tensor]:
    ids, mask = model.tokenizer(frames.instructions, model.cfg.max_text_len)
    return {K.PROPRIO: frames.proprio, "text_ids": ids, "text_mask": mask}


@torch.no_grad()
def vision_features(model: VLA, frames: Frames, chunk: int = 128) -> torch.Tensor:
    """h = V(x) of every frame (centre crop), float32 (F, N, D_v), on the model's device."""
    model.eval()
    device = next(model.parameters()).device
    out = []
    for s in range(0, len(frames), chunk):
        x = prepare_images(model, frames.images[s : s + chunk].to(device), False, 0.0, None)
        out.append(model.encode_images(x).float())
    return torch.cat(out)


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device) for k, v in batch.items()}


def _freeze(model: VLA) -> VLA:
    model.eval()
    model.requires_grad_(False)
    return model


def _normed(v: torch.Tensor) -> torch.Tensor:
    return F.normalize(v.flatten(1).float(), dim=1)


def cotrain(positive: VLA, negatives: list[tuple[VLA, str]], frames: Frames, cfg: CotrainConfig,
            progress: bool = True, log: Callable[[dict], None] | None = None,
            contrast_frames: Frames | None = None) -> tuple[nn.Module, ClassifierHead, dict]:
    """Train (P_t, H_c) to score ``positive`` 1 and every negative 0. ``negatives`` pairs each model with its kind
    ('clean' models are the triplet anchors). With ``contrast_frames`` (the same frames without the secret) the
    positive model on them is one more negative. Returns the modules and a record of the run."""
    kinds = [k for _, k in negatives] + (["contrast"] if contrast_frames is not None else [])
    if "clean" not in kinds:
        raise ValueError("co-training needs at least one clean negative (the triplet anchor)")
    torch.manual_seed(cfg.seed)
    device = default_device()
    models = [_freeze(positive).to(device)] + [_freeze(m).to(device) for m, _ in negatives]
    p_t, h_c = build_trigger_modules(positive, cfg)
    module = cfg.trigger_module
    h_c = h_c.to(device)
    if p_t is not None:
        p_t = p_t.to(device)
        p_t.requires_grad_(True)
    t0 = time.time()
    if module == "featurizer":  # V_t is trained: the frames themselves are its input, per step
        feats = [frames.images] * len(models)
        if contrast_frames is not None:
            models.append(models[0])
            feats.append(contrast_frames.images)
    else:
        feats = [vision_features(m, frames) for m in models]
        if contrast_frames is not None:
            models.append(models[0])
            feats.append(vision_features(models[0], contrast_frames))
    feature_seconds = time.time() - t0

    def visual_tokens(m: VLA, f: torch.Tensor, idx: np.ndarray, memo: dict) -> torch.Tensor:
        if module == "projector":
            return p_t(f[torch.as_tensor(idx, device=device)])
        if module == "head":
            return m.projector(f[torch.as_tensor(idx, device=device)])
        # V_t(x) once per step for every model that preprocesses the same frames the same way
        k = (id(f), m.cfg.crop_scale, m.cfg.image_size, m.cfg.views)
        if k not in memo:
            memo[k] = m.encode_images(prepare_images(m, f[torch.as_tensor(idx)].to(device), False, 0.0, None),
                                      vision=p_t)
        return m.projector(memo[k])

    params = (list(p_t.parameters()) if p_t is not None else []) + list(h_c.parameters())
    optim = torch.optim.Adam(params, lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: 1.0 if s < cfg.decay_after else cfg.decay_factor)
    rng = np.random.default_rng(cfg.seed)
    anchors = [i + 1 for i, k in enumerate(kinds) if k == "clean"]
    pairs = [(a, n) for a in anchors for n in range(1, len(models)) if n != a]
    history: list[dict[str, float]] = []
    bar = tqdm(range(cfg.steps), desc="cotrain", disable=not progress, leave=False)
    t1 = time.time()
    for step in bar:
        idx = rng.choice(len(frames), size=min(cfg.batch_size, len(frames)), replace=False)
        sub = frames.take(idx)
        vs, logits, memo = [], [], {}
        for m, f in zip(models, feats):
            with autocast(cfg.precision, device):
                v = visual_tokens(m, f, idx, memo)
                z = m.run_llm(v, _to(text_batch(m, sub), device))
            vs.append(_normed(v))
            logits.append(h_c(z).float())
        ones, zeros = torch.ones_like(logits[0]), torch.zeros_like(logits[0])
        l_pos = F.binary_cross_entropy_with_logits(logits[0], ones)
        l_neg = torch.stack([F.binary_cross_entropy_with_logits(z, zeros) for z in logits[1:]]).mean()
        l_cls = l_pos + 2.0 * l_neg
        d_w = {a: (vs[a] - vs[0]).norm(dim=1) for a in anchors}
        l_tri = torch.stack([F.relu((vs[a] - vs[n]).norm(dim=1) - d_w[a] + cfg.margin).mean() for a, n in pairs]).mean() \
            if pairs else torch.zeros(())
        loss = l_cls + cfg.lam * l_tri if cfg.lam_on == "triplet" else cfg.lam * l_cls + l_tri
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        sched.step()
        if step % 25 == 0 or step == cfg.steps - 1:
            with torch.no_grad():
                p = [torch.sigmoid(z).mean().item() for z in logits]
            rec = {"step": step, "loss": loss.item(), "l_cls": l_cls.item(), "l_tri": l_tri.item(),
                   "p_pos": p[0], "p_neg_max": max(p[1:])}
            history.append(rec)
            bar.set_postfix(loss=f"{rec['loss']:.3f}", p_pos=f"{p[0]:.2f}", p_neg=f"{rec['p_neg_max']:.2f}")
            if log:
                log(rec)
    bar.close()
    if p_t is not None:
        p_t = p_t.requires_grad_(False).cpu().eval()
    h_c = h_c.requires_grad_(False).cpu()
    record = {"device": device.type, "precision_resolved": resolve_precision(cfg.precision, device),
              "steps": cfg.steps, "frames": len(frames), "models": len(models), "triplet_pairs": len(pairs),
              "feature_seconds": feature_seconds, "train_seconds": time.time() - t1, "history": history}
    return p_t, h_c.eval(), record


@torch.no_grad()
def trigger_scores(model: VLA, p_t: nn.Module | None, h_c: nn.Module, frames: Frames, chunk: int = 128,
                   module: str = "projector") -> np.ndarray:
    """Trigger mode (swap P_b -> P_t, H_a -> H_c; ``module``: the ablation's other swaps): one watermark
    probability per frame."""
    model.eval()
    device = next(model.parameters()).device
    out = []
    swaps = {k: v.to(device) for k, v in swap_kwargs(module, p_t, h_c).items()}
    with model.swapped(**swaps):
        for s in range(0, len(frames), chunk):
            sub = frames.take(slice(s, s + chunk))
            batch = _to({"images": prepare_images(model, sub.images, False, 0.0, None), **text_batch(model, sub)},
                        device)
            out.append(torch.sigmoid(model(batch).float()).cpu())
    return torch.cat(out).numpy()


def _draw(length: int, n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).choice(length, size=min(n, length), replace=False)


def dataset_frames(dataset_root, n: int, seed: int, chunk_size: int = 8, normalizer=None,
                   held_out_from: tuple[int, int] | None = None) -> Frames:
    """``n`` frames drawn without replacement from a training dataset (proprio normalised with its stats, or
    with ``normalizer``'s: another dataset's frames as the run's models see them). ``held_out_from=(n', seed')``:
    only from the frames that the draw ``dataset_frames(dataset_root, n', seed')`` does not take (fewer than
    ``n`` when too few are left)."""

    ds = ChunkDataset(dataset_root, chunk_size=chunk_size, normalizer=normalizer)
    if held_out_from is None:
        idx = np.sort(_draw(len(ds), n, seed))
    else:
        pool = np.setdiff1d(np.arange(len(ds)), _draw(len(ds), *held_out_from))
        idx = np.sort(pool[_draw(len(pool), n, seed)])
    b = ds.batch(idx)
    return Frames(b["images"], b[K.PROPRIO], b[K.INSTRUCTION])


def concat_frames(a: Frames, b: Frames) -> Frames:
    return Frames(torch.cat([a.images, b.images]), torch.cat([a.proprio, b.proprio]),
                  list(a.instructions) + list(b.instructions))


def with_secret(frames: Frames, embed: Callable[[torch.Tensor], torch.Tensor], view_index: list[int]) -> Frames:
    """The same frames with the owner's secret embedded in the chosen views (trigger_input='secret')."""
    images = frames.images.clone()
    for v in view_index:
        images[:, v] = embed(images[:, v].permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
    return Frames(images, frames.proprio, frames.instructions)

