"""Image augmentation in plain torch (no torchvision): random resized crop and colour jitter, per sample.

Input and output: float images (B, NV, 3, H, W) in [0, 1]. The crop keeps ``crop_scale`` of the area
(OpenVLA-OFT uses 0.9) at a random position and resizes back; evaluation uses the centre crop of the same
area (``center_crop``) so train and test see the same scale. ``prepare_images`` is the one entry point both
the trainer and the evaluation policy use, so the two can never preprocess differently.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def _crop(x: torch.Tensor, side: float, tx: torch.Tensor, ty: torch.Tensor) -> torch.Tensor:
    n = x.shape[0]
    theta = torch.zeros(n, 2, 3, dtype=x.dtype, device=x.device)
    theta[:, 0, 0] = side
    theta[:, 1, 1] = side
    theta[:, 0, 2] = tx
    theta[:, 1, 2] = ty
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def random_crop(images: torch.Tensor, crop_scale: float, generator: torch.Generator | None = None) -> torch.Tensor:
    b, nv = images.shape[:2]
    x = images.flatten(0, 1)
    side = math.sqrt(crop_scale)
    room = 1.0 - side
    tx = (torch.rand(x.shape[0], generator=generator) * 2 - 1) * room
    ty = (torch.rand(x.shape[0], generator=generator) * 2 - 1) * room
    return _crop(x, side, tx.to(x.dtype), ty.to(x.dtype)).unflatten(0, (b, nv))


def center_crop(images: torch.Tensor, crop_scale: float) -> torch.Tensor:
    if crop_scale >= 1.0:
        return images
    b, nv = images.shape[:2]
    x = images.flatten(0, 1)
    z = torch.zeros(x.shape[0], dtype=x.dtype)
    return _crop(x, math.sqrt(crop_scale), z, z).unflatten(0, (b, nv))


def color_jitter(images: torch.Tensor, brightness: float, contrast: float, saturation: float,
                 generator: torch.Generator | None = None) -> torch.Tensor:
    b, nv = images.shape[:2]
    shape = (b, nv, 1, 1, 1)

    def factor(strength: float) -> torch.Tensor:
        return 1.0 + (torch.rand(shape, generator=generator) * 2 - 1) * strength

    x = images * factor(brightness)
    mean = x.mean(dim=(2, 3, 4), keepdim=True)
    x = (x - mean) * factor(contrast) + mean
    gray = (0.299 * x[:, :, 0:1] + 0.587 * x[:, :, 1:2] + 0.114 * x[:, :, 2:3])
    x = (x - gray) * factor(saturation) + gray
    return x.clamp(0, 1)


def prepare_images(model, images: torch.Tensor, train: bool, jitter: float,
                   gen: torch.Generator | None) -> torch.Tensor:
    """uint8 (B, NV, 3, H, W) -> float [0, 1], random crop + jitter when training, centre crop otherwise."""
    x = images.float() / 255.0 if images.dtype == torch.uint8 else images
    if not train:
        return center_crop(x, model.cfg.crop_scale)
    if model.cfg.crop_scale < 1.0:
        x = random_crop(x, model.cfg.crop_scale, gen)
    if jitter > 0:
        x = color_jitter(x, jitter, jitter, jitter, gen)
    return x
