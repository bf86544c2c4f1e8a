"""The model config shared by every compact VLA family (each family reads the fields it documents)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from guardvla.config import Config
from guardvla.plugins import plugin_folders

VISION_BACKBONES = ("cnn", "fused-vit", "siglip")


SIZE_LIMITS = {"vision_layers": 512, "num_layers": 512, "expert_layers": 512, "vision_grid": 256, "chunk_size": 4096,
               "flow_steps": 1024}
"""The largest value of each size field a model config may ask for (others: 65536); the paper-size families are
well inside them."""


@dataclass(frozen=True)
class ModelConfig(Config):
    family: str = "oft-compact"
    """Family name in the model registry (a folder under guardvla/models)."""
    image_size: int = 96
    """Side of the square input views; frames of another size are resized."""
    vision: str = "cnn"
    """Vision backbone V: 'cnn' (small conv net), 'fused-vit' (DINOv2 + SigLIP patch features, channel-fused,
    Prismatic's) or 'siglip' (one SigLIP ViT, PaliGemma's)."""
    vision_width: int = 128
    """Channels of the CNN's last stage, or the hidden size of each ViT."""
    vision_grid: int = 4
    """Visual tokens per view are pooled to a grid x grid map (CNN only)."""
    vision_layers: int = 4
    """Transformer layers of each ViT (fused-vit, siglip)."""
    patch_size: int = 16
    hidden_size: int = 256
    """Width of the LLM L."""
    num_layers: int = 4
    num_heads: int = 4
    num_kv_heads: int = 0
    """Key/value heads of L (grouped-query attention: Qwen2.5-0.5B has 2, Gemma 2B 1); 0 = num_heads."""
    intermediate_size: int = 512
    max_text_len: int = 16
    vocab_size: int = 512
    """Size the locally trained byte-level BPE tokenizer is asked for."""
    chunk_size: int = 8
    """Actions predicted in parallel per forward pass (OpenVLA-OFT's chunk)."""
    projector_hidden: int = 512
    head_hidden: int = 512
    bridge_layers: int = 0
    """adapter-compact: LLM layers the bridge head reads (0 = all)."""
    dropout: float = 0.0
    crop_scale: float = 0.9
    """Training takes random crops of this area fraction (OpenVLA-OFT: 0.9); inference the centre crop."""
    flow_steps: int = 10
    """pi-compact: Euler steps of the flow-matching action expert from noise to actions."""
    expert_layers: int = 2
    """pi-compact: transformer blocks of the action expert."""
    expert_width: int = 0
    """pi-compact: width of the action expert (0 = hidden_size; pi0's expert is narrower than its LLM)."""
    views: int = 2
    """How many of the observation's views V reads, in IMAGE_KEYS order: 2 (third-person and wrist) or 1
    (third-person only, what the one-view fine-tuning attack reduces a released model to)."""

    def validate(self) -> None:
        families = plugin_folders(str(Path(__file__)), "modeling")
        self._check(self.family in families, "family", f"must be one of {', '.join(families)}")
        self._check(32 <= self.image_size <= 4096, "image_size", "must be in [32, 4096]")
        self._check(self.vision in VISION_BACKBONES, "vision", f"must be one of {VISION_BACKBONES}")
        self._check(self.image_size % self.patch_size == 0 or self.vision == "cnn", "image_size",
                    f"must be a multiple of patch_size={self.patch_size} for a ViT backbone")
        for f in ("vision_width", "vision_grid", "vision_layers", "hidden_size", "num_layers", "num_heads",
                  "intermediate_size", "max_text_len", "chunk_size", "projector_hidden", "head_hidden", "flow_steps",
                  "expert_layers"):
            self._check(getattr(self, f) > 0, f, "must be > 0")
            self._check(getattr(self, f) <= SIZE_LIMITS.get(f, 65536), f,
                        f"must be <= {SIZE_LIMITS.get(f, 65536)} (a checkpoint asking for more is refused, not "
                        "allocated)")
        self._check(self.hidden_size % self.num_heads == 0, "hidden_size", f"must be divisible by num_heads={self.num_heads}")
        self._check(260 <= self.vocab_size <= 1 << 22, "vocab_size", "must be in [260, 2^22] (byte alphabet + PAD)")
        self._check(0 <= self.bridge_layers <= self.num_layers, "bridge_layers", "must be in [0, num_layers]")
        self._check(0.0 <= self.dropout < 1.0, "dropout", "must be in [0, 1)")
        self._check(0.3 <= self.crop_scale <= 1.0, "crop_scale", "must be in [0.3, 1]")
        self._check(self.views in (1, 2), "views", "must be 1 or 2")
        self._check(self.expert_width >= 0, "expert_width", "must be >= 0 (0 = hidden_size)")
        self._check(self.num_kv_heads >= 0 and (self.num_kv_heads == 0 or self.num_heads % self.num_kv_heads == 0),
                    "num_kv_heads", f"must be 0 or divide num_heads={self.num_heads}")
