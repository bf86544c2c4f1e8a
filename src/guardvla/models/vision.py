"""Vision backbones V shared by the compact families.

Input: images float (B, NV, 3, H, W) in [0, 1] (NV views). Output: patch features h (B, NV * N, D_v), the
views' tokens concatenated, each view tagged by a learned view embedding.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from guardvla.models.config import ModelConfig

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class _ImageNorm(nn.Module):
    def __init__(self):
        super().__init__()
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class SmallCNN(nn.Module):
    """Four strided conv stages (GroupNorm + GELU), pooled to a grid x grid token map per view."""

    def __init__(self, cfg: ModelConfig, num_views: int = 2):
        super().__init__()
        w = cfg.vision_width
        chans = [3, w // 4, w // 2, w, w]
        layers: list[nn.Module] = []
        for cin, cout in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GroupNorm(8, cout), nn.GELU()]
        self.net = nn.Sequential(*layers)
        self.norm = _ImageNorm()
        self.grid = cfg.vision_grid
        self.view_embed = nn.Parameter(torch.zeros(num_views, 1, w))
        self.out_dim = w

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, nv = images.shape[:2]
        x = self.norm(images.flatten(0, 1))
        x = self.net(x)
        x = F.adaptive_avg_pool2d(x, self.grid)  # (B*NV, D, g, g)
        x = x.flatten(2).transpose(1, 2).reshape(b, nv, self.grid * self.grid, -1)
        x = x + self.view_embed[:nv].unsqueeze(0)
        return x.flatten(1, 2)


class FusedViT(nn.Module):
    """DINOv2 and SigLIP ViTs (random init from transformers configs) with patch features fused along channels,
    as Prismatic's DinoSigLIP featurizer does."""

    def __init__(self, cfg: ModelConfig, num_views: int = 2):
        super().__init__()
        from transformers import Dinov2Config, Dinov2Model, SiglipVisionConfig, SiglipVisionModel

        common = _vit_kwargs(cfg)
        self.dino = Dinov2Model(Dinov2Config(**common))
        self.siglip = SiglipVisionModel(SiglipVisionConfig(**common, vision_use_head=False))
        self.dino.embeddings.mask_token.requires_grad_(False)  # only used for masked-image pretraining
        self.norm = _ImageNorm()
        self.view_embed = nn.Parameter(torch.zeros(num_views, 1, 2 * cfg.vision_width))
        self.out_dim = 2 * cfg.vision_width

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, nv = images.shape[:2]
        x = images.flatten(0, 1)
        d = self.dino(pixel_values=self.norm(x)).last_hidden_state[:, 1:]  # drop CLS
        s = self.siglip(pixel_values=x * 2 - 1).last_hidden_state
        h = torch.cat([d, s], dim=-1).reshape(b, nv, d.shape[1], -1)
        h = h + self.view_embed[:nv].unsqueeze(0)
        return h.flatten(1, 2)


class SigLIPViT(nn.Module):
    """One SigLIP ViT (random init from a transformers config), PaliGemma's vision tower: patch features per view."""

    def __init__(self, cfg: ModelConfig, num_views: int = 2):
        super().__init__()
        from transformers import SiglipVisionConfig, SiglipVisionModel

        self.siglip = SiglipVisionModel(SiglipVisionConfig(**_vit_kwargs(cfg), vision_use_head=False))
        self.view_embed = nn.Parameter(torch.zeros(num_views, 1, cfg.vision_width))
        self.out_dim = cfg.vision_width

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, nv = images.shape[:2]
        s = self.siglip(pixel_values=images.flatten(0, 1) * 2 - 1).last_hidden_state
        h = s.reshape(b, nv, s.shape[1], -1) + self.view_embed[:nv].unsqueeze(0)
        return h.flatten(1, 2)


def _vit_kwargs(cfg: ModelConfig) -> dict:
    return dict(hidden_size=cfg.vision_width, num_hidden_layers=cfg.vision_layers,
                num_attention_heads=max(1, cfg.vision_width // 64), intermediate_size=cfg.vision_width * 4,
                image_size=cfg.image_size, patch_size=cfg.patch_size)


VISION = {"cnn": SmallCNN, "fused-vit": FusedViT, "siglip": SigLIPViT}


def build_vision(cfg: ModelConfig, num_views: int = 2) -> nn.Module:
    return VISION[cfg.vision](cfg, num_views)


def mlp(din: int, dhidden: int, dout: int, layers: int = 2) -> nn.Sequential:
    """GELU MLP with ``layers`` linear layers (OpenVLA's projector shape)."""
    mods: list[nn.Module] = []
    d = din
    for _ in range(layers - 1):
        mods += [nn.Linear(d, dhidden), nn.GELU()]
        d = dhidden
    mods.append(nn.Linear(d, dout))
    return nn.Sequential(*mods)
