"""The learned carrier's networks: a fully convolutional encoder (frame + message -> bounded residual) and a
decoder (frame -> message logits), HiDDeN-style, so they run on frames of any size.

Encoder: the message is broadcast to L constant planes, concatenated with the frame and its features; a small
conv net predicts a residual, bounded by ``max_residual`` (tanh) and scaled by the config's strength.
Decoder: strided convs, global average pooling, a linear layer to L logits.
"""

from __future__ import annotations

import torch
import torch.nn as nn


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.BatchNorm2d(cout), nn.GELU())


class StampEncoder(nn.Module):
    def __init__(self, bits: int, width: int = 32, depth: int = 3):
        super().__init__()
        self.bits = bits
        self.features = nn.Sequential(_block(3, width), *[_block(width, width) for _ in range(depth - 1)])
        self.fuse = nn.Sequential(_block(width + bits + 3, width), nn.Conv2d(width, 3, 1))

    def forward(self, x: torch.Tensor, m: torch.Tensor, max_residual: float) -> torch.Tensor:
        """x (N, 3, H, W) in [0, 1], m (N, L) in {0, 1} -> residual (N, 3, H, W) in [-max, max]."""
        h, w = x.shape[-2:]
        planes = (m.float() * 2 - 1)[:, :, None, None].expand(-1, -1, h, w)
        r = self.fuse(torch.cat([self.features(x), planes, x], 1))
        return torch.tanh(r) * max_residual


class StampDecoder(nn.Module):
    def __init__(self, bits: int, width: int = 32, depth: int = 4):
        super().__init__()
        layers = [_block(3, width)]
        for i in range(depth):
            layers.append(_block(width, width, stride=2 if i < depth - 1 else 1))
        self.net = nn.Sequential(*layers)
        self.head = nn.Linear(width, bits)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.net(x).mean(dim=(2, 3)))
