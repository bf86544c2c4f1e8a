"""Fidelity and robustness metrics for carriers: PSNR, SSIM, bit accuracy under JPEG and resizing."""

from __future__ import annotations

import io

import numpy as np
import torch
import torch.nn.functional as F


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over frames of the PSNR in dB between uint8 batches (N, H, W, 3)."""
    mse = ((a.astype(np.float64) - b.astype(np.float64)) ** 2).reshape(len(a), -1).mean(1)
    return float(np.mean(10 * np.log10(255.0**2 / np.maximum(mse, 1e-10))))


def ssim(a: np.ndarray, b: np.ndarray, window: int = 11, sigma: float = 1.5) -> float:
    """Mean SSIM (Wang et al. 2004: Gaussian window 11, sigma 1.5, K1 0.01, K2 0.03) over frames and channels."""
    x = torch.from_numpy(a).permute(0, 3, 1, 2).double()
    y = torch.from_numpy(b).permute(0, 3, 1, 2).double()
    g = torch.exp(-((torch.arange(window) - window // 2).double() ** 2) / (2 * sigma**2))
    g = (g / g.sum())
    k = (g[:, None] * g[None, :]).expand(3, 1, window, window)

    def blur(t):
        return F.conv2d(t, k, groups=3)

    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
    return float(s.mean())


def jpeg(frames: np.ndarray, quality: int = 75) -> np.ndarray:
    from PIL import Image

    out = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="JPEG", quality=quality)
        out.append(np.array(Image.open(buf).convert("RGB")))
    return np.stack(out)


def resize_back(frames: np.ndarray, factor: float = 0.9) -> np.ndarray:
    from PIL import Image

    h, w = frames.shape[1:3]
    small = (max(1, round(w * factor)), max(1, round(h * factor)))
    return np.stack([np.array(Image.fromarray(f).resize(small, Image.BILINEAR).resize((w, h), Image.BILINEAR))
                     for f in frames])


def bit_accuracy(decoded: np.ndarray, message: tuple[int, ...]) -> float:
    return float((decoded == np.asarray(message)[None]).mean())
