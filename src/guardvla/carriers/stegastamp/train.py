"""Train the stegastamp encoder/decoder on frames of an episode dataset (HiDDeN-style, CPU or GPU).

Loss = BCE(decoder(noise(x + E(x, m))), m) + w_img * MSE(E(x, m)), with w_img raised when the residual's PSNR
falls under the target and lowered when the bits lag. Noise layers between encoder and decoder: identity,
Gaussian noise, blur, resize down and back, and a differentiable JPEG stand-in (8 x 8 block DCT with rounding
of high frequencies by a straight-through estimator). Held-out frames (other episodes) are scored with real
JPEG q75 at the end. Writes ``stegastamp.safetensors``, ``stegastamp.json``, ``metrics.jsonl`` and
``report.json`` (with whether the weights pass SHIP_RULE); a finished training with the same settings is reused.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from guardvla import constants as K
from guardvla.carriers.metrics import jpeg, psnr
from guardvla.carriers.stegastamp.carrier import META, WEIGHTS
from guardvla.carriers.stegastamp.model import StampDecoder, StampEncoder
from guardvla.config import GuardVLAError
from guardvla.data import format as F_
from guardvla.io import JsonlLogger, atomic_save, atomic_write_json

SHIP_RULE = "bit accuracy >= 0.99 at >= 35 dB on held-out frames"
"""What trained weights must reach before they ship with the package (``ships``)."""


def ships(report: dict) -> bool:
    """Whether a training report's held-out numbers pass SHIP_RULE."""
    return report["heldout_bit_acc"] >= 0.99 and report["heldout_psnr_db"] >= 35.0


def _frames(dataset: Path, every: int = 4) -> tuple[np.ndarray, np.ndarray]:
    eps = F_.list_episodes(dataset)
    if not eps:
        raise GuardVLAError(f"no episodes in {dataset}")
    held = set(range(0, len(eps), 10))  # every 10th episode is held out
    tr, te = [], []
    for i, p in enumerate(eps):
        ep = F_.read_episode(p)
        fr = np.concatenate([ep[K.THIRD_PERSON][::every], ep[K.WRIST][::every]])
        (te if i in held else tr).append(fr)
    return np.concatenate(tr), np.concatenate(te)


def _dct_matrix(n: int = 8) -> torch.Tensor:
    k = torch.arange(n).double()
    m = torch.cos(math.pi * (2 * k[None, :] + 1) * k[:, None] / (2 * n)) * math.sqrt(2 / n)
    m[0] /= math.sqrt(2)
    return m.float()


def _jpeg_like(x: torch.Tensor, step: float = 0.04) -> torch.Tensor:
    """Block DCT, quantise frequencies with a step growing with frequency (straight-through), inverse DCT."""
    n, c, h, w = x.shape
    ph, pw = (-h) % 8, (-w) % 8
    xp = F.pad(x, (0, pw, 0, ph), mode="replicate")
    H, W = xp.shape[-2:]
    d = _dct_matrix().to(x)
    blocks = xp.unfold(2, 8, 8).unfold(3, 8, 8)  # (n, c, H/8, W/8, 8, 8)
    coef = d @ blocks @ d.T
    freq = torch.arange(8)[:, None] + torch.arange(8)[None, :]
    q = (step * (1 + freq)).to(x)
    quant = torch.round(coef / q) * q
    coef = coef + (quant - coef).detach()
    out = d.T @ coef @ d
    out = out.permute(0, 1, 2, 4, 3, 5).reshape(n, c, H, W)
    return out[..., :h, :w]


def _noise(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    k = int(torch.randint(0, 5, (1,), generator=g))
    if k == 1:
        return x + torch.randn(x.shape, generator=g) * 0.01
    if k == 2:
        return F.avg_pool2d(x, 3, 1, 1, count_include_pad=False)
    if k == 3:
        h, w = x.shape[-2:]
        s = F.interpolate(x, scale_factor=0.85, mode="bilinear", align_corners=False)
        return F.interpolate(s, size=(h, w), mode="bilinear", align_corners=False)
    if k == 4:
        return _jpeg_like(x)
    return x


def _recalibrate_norms(enc, dec, frames: np.ndarray, bits: int, max_residual: float, g: torch.Generator,
                       rng: np.random.Generator, batches: int = 40, batch_size: int = 32) -> None:
    """Batch-norm statistics measured again as the carrier is used: the encoder on whole clean frames, then the
    decoder on whole marked frames. The running statistics of training (crops, the decoder behind the noise
    layers) leave the decoder in eval mode near chance on whole frames (72% bits where batch statistics give
    98%, measured here), so they are replaced by a cumulative average over ``batches`` batches."""
    def reset(model):
        for mod in model.modules():
            if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
                mod.reset_running_stats()
                mod.momentum = None  # a cumulative average
        model.train()

    with torch.no_grad():
        for model in (enc, dec):
            reset(model)
            for _ in range(batches):
                x = torch.from_numpy(frames[rng.integers(0, len(frames), batch_size)]).permute(0, 3, 1, 2).float() / 255
                m = torch.randint(0, 2, (batch_size, bits), generator=g).float()
                xs = (x + enc(x, m, max_residual)).clamp(0, 1)
                if model is dec:
                    dec(xs)
            model.eval()


def train_stegastamp(dataset: Path, out: Path, bits: int = 6, steps: int = 3000, batch_size: int = 32,
                     crop: int = 64, lr: float = 1e-3, width: int = 32, max_residual: float = 0.06,
                     target_psnr: float = 36.0, seed: int = 0, max_minutes: float = 0.0,
                     progress: bool = True) -> dict:
    settings = {"dataset": str(dataset), "bits": bits, "steps": steps, "batch_size": batch_size, "crop": crop,
                "lr": lr, "width": width, "max_residual": max_residual, "target_psnr": target_psnr, "seed": seed,
                "max_minutes": max_minutes}
    done = Path(out) / "report.json"
    if done.is_file() and (Path(out) / WEIGHTS).is_file():
        old = json.loads(done.read_text())
        if old.get("settings") == settings:
            return old
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    train_fr, test_fr = _frames(Path(dataset))
    enc, dec = StampEncoder(bits, width), StampDecoder(bits, width)
    opt = torch.optim.Adam(list(enc.parameters()) + list(dec.parameters()), lr=lr)
    w_img = 1.0
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = JsonlLogger(out / "metrics.jsonl")
    t0 = time.time()
    step, acc, p = 0, float("nan"), float("nan")
    for step in tqdm(range(1, steps + 1), desc="stegastamp", disable=not progress, leave=False):
        if max_minutes and (time.time() - t0) / 60 > max_minutes:
            break
        idx = rng.integers(0, len(train_fr), batch_size)
        h, w = train_fr.shape[1:3]
        y0, x0 = rng.integers(0, h - crop + 1), rng.integers(0, w - crop + 1)
        x = torch.from_numpy(train_fr[idx, y0 : y0 + crop, x0 : x0 + crop]).permute(0, 3, 1, 2).float() / 255
        m = torch.randint(0, 2, (batch_size, bits), generator=g).float()
        r = enc(x, m, max_residual)
        xs = (x + r).clamp(0, 1)
        logits = dec(_noise(xs, g))
        mse = (r**2).mean()
        bce = F.binary_cross_entropy_with_logits(logits, m)
        loss = bce + w_img * 100 * mse
        opt.zero_grad()
        loss.backward()
        opt.step()
        p = 10 * math.log10(1 / max(float(mse.detach()), 1e-10))
        acc = float(((logits > 0).float() == m).float().mean())
        w_img = w_img * 1.01 if p < target_psnr else max(w_img / 1.01, 1e-3) if acc < 0.99 else w_img
        if step % 50 == 0:
            log.log(step=step, bce=float(bce), psnr=p, bit_acc=acc, w_img=w_img)
    log.close()
    _recalibrate_norms(enc, dec, train_fr, bits, max_residual, g, rng, batch_size=batch_size)
    from safetensors.torch import save_file

    state = {**{f"enc.{k}": v for k, v in enc.state_dict().items()}, **{f"dec.{k}": v for k, v in dec.state_dict().items()}}
    atomic_save(out / WEIGHTS, lambda tmp: save_file({k: v.contiguous() for k, v in state.items()}, tmp),
                suffix=".safetensors")
    meta = {"bits": bits, "width": width, "max_residual": max_residual, "steps": step, "seed": seed,
            "dataset": str(dataset), "minutes": (time.time() - t0) / 60}
    atomic_write_json(out / META, meta)
    # held-out evaluation with real JPEG
    with torch.no_grad():
        x = torch.from_numpy(test_fr[:256]).permute(0, 3, 1, 2).float() / 255
        m = torch.randint(0, 2, (x.shape[0], bits), generator=g).float()
        xs = (x + enc(x, m, max_residual)).clamp(0, 1)
        marked = (xs * 255).round().byte().permute(0, 2, 3, 1).numpy()
        clean = test_fr[:256]

        def acc_of(fr):
            lg = dec(torch.from_numpy(fr).permute(0, 3, 1, 2).float() / 255)
            return float(((lg > 0).float() == m).float().mean())

        h, w = marked.shape[1:3]  # the same frames cut to the training crop: does the size or the frames fail?
        y0, x0 = (h - crop) // 2, (w - crop) // 2
        crops = (x[:, :, y0:y0 + crop, x0:x0 + crop] + enc(x[:, :, y0:y0 + crop, x0:x0 + crop], m, max_residual))
        crops = (crops.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).numpy()
        report = {**meta, "heldout_frames": int(x.shape[0]), "heldout_psnr_db": psnr(clean, marked),
                  "heldout_bit_acc": acc_of(marked), "heldout_bit_acc_jpeg75": acc_of(jpeg(marked, 75)),
                  "heldout_bit_acc_crop": acc_of(crops), "last_batch_bit_acc": acc, "last_batch_psnr_db": p}
    report.update(shipped=ships(report), ship_rule=SHIP_RULE, settings=settings)
    atomic_write_json(out / "report.json", report)
    return report
