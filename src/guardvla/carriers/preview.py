"""A picture of a carrier on a frame: before, after, and the residual amplified (for the docs and the CLI)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from guardvla.carriers.base import Carrier
from guardvla.io import atomic_save


def preview(carrier: Carrier, frame: np.ndarray, message: str, amplify: float = 20.0) -> np.ndarray:
    """(H, 3W, 3) uint8: frame | watermarked | |x_s - x| x amplify (around grey for signed residuals)."""
    marked = carrier.embed(frame, message)
    diff = marked.astype(np.float32) - frame.astype(np.float32)
    resid = np.clip(128 + diff * amplify, 0, 255).astype(np.uint8)
    return np.concatenate([frame, marked, resid], axis=1)


def save_png(path: Path, image: np.ndarray, scale: int = 1) -> None:
    import imageio.v2 as imageio

    if scale > 1:
        image = np.kron(image, np.ones((scale, scale, 1), dtype=np.uint8))
    atomic_save(Path(path), lambda tmp: imageio.imwrite(tmp, image, format="PNG"), suffix=".png")
