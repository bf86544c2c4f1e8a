"""The VLA interface: the paper's four parts as named submodules, and the swap API.

Benign mode:   h = V(x);  v = P_b(h);  z = L(i, v, proprio, queries);  a = H_a(z)
Trigger mode:  h = V(x);  v = P_t(h);  z = L(i, v, proprio, queries);  p = H_c(z)

Submodules (same names in every family): ``vision`` (V), ``projector`` (P), ``llm`` (L, a transformers decoder),
``action_head`` (H). Swapping is one call: ``with model.swapped(projector=P_t, head=H_c): p = model(batch)``.
A head is any module taking an :class:`LLMOutput`.

Batch dict (tensors): ``images`` uint8 or float (B, NV, 3, H, W); ``proprio`` float (B, PROPRIO_DIM), already
normalised; ``text_ids``/``text_mask`` long (B, T_text). Benign output: normalised action chunk (B, chunk, 7).
"""

from __future__ import annotations

import abc
import contextlib
import json
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import torch
import torch.nn as nn
import torch.nn.functional as F

from guardvla import constants as K
from guardvla.config import GuardVLAError
from guardvla.data.normalize import Normalizer
from guardvla.io import readable
from guardvla.models.config import ModelConfig
from guardvla.models.tokenizer import InstructionTokenizer
from guardvla.models.vision import build_vision, mlp

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


@dataclass
class LLMOutput:
    """What a head sees: every layer's hidden states and where each segment of the sequence lies."""

    hidden_states: tuple[torch.Tensor, ...]  # (num_layers + 1) x (B, T, D); [0] = input embeddings
    segments: dict[str, slice]  # "text", "visual", "proprio", "query"
    attention_mask: torch.Tensor  # (B, T)
    extras: dict[str, torch.Tensor] = field(default_factory=dict)  # what a family's head reads besides L's states

    @property
    def last(self) -> torch.Tensor:
        return self.hidden_states[-1]


class VLA(nn.Module, abc.ABC):
    """Base of every compact family. Subclasses build ``llm`` and ``action_head`` in ``build``."""

    family: str = ""

    def __init__(self, cfg: ModelConfig, tokenizer: InstructionTokenizer, normalizer: Normalizer | None = None,
                 arch: dict[str, Any] | None = None):
        super().__init__()
        self.cfg = cfg
        self.tokenizer = tokenizer
        self.normalizer = normalizer
        self.arch = dict(arch or {})  # what a family in another project's layout needs beyond ModelConfig (saved)
        self.build_modules()

    @classmethod
    def load_tokenizer(cls, folder: Path, arch: dict[str, Any] | None) -> InstructionTokenizer:
        return InstructionTokenizer.load(folder)

    def build_modules(self) -> None:
        """The compact layout: V, P_b, the proprio projector, text embeddings, action queries, L and H_a."""
        cfg, tokenizer = self.cfg, self.tokenizer
        self.vision = build_vision(cfg)
        self.projector = mlp(self.vision.out_dim, cfg.projector_hidden, cfg.hidden_size)
        self.proprio_projector = mlp(K.PROPRIO_DIM, cfg.hidden_size, cfg.hidden_size)
        self.text_embed = nn.Embedding(tokenizer.vocab_size, cfg.hidden_size)
        self.queries = nn.Parameter(torch.randn(cfg.chunk_size, cfg.hidden_size) * 0.02)
        self.llm = self.build_llm()
        self.llm.get_input_embeddings().requires_grad_(False)  # unused: text enters through text_embed
        self.action_head = self.build_action_head()

    # --- what a family provides ----------------------------------------------------------------------------
    @abc.abstractmethod
    def build_llm(self) -> nn.Module:
        """A transformers decoder model (LlamaModel, Qwen2Model, ...) that accepts ``inputs_embeds``."""

    @abc.abstractmethod
    def build_action_head(self) -> nn.Module:
        """H_a: LLMOutput -> normalised action chunk (B, chunk_size, ACTION_DIM)."""

    # --- the pipeline ---------------------------------------------------------------------------------------
    def encode_images(self, images: torch.Tensor, vision: nn.Module | None = None) -> torch.Tensor:
        """V: (B, NV, 3, H, W) uint8 or [0, 1] float -> h (B, N, D_v) (``vision``: another encoder of V's shape,
        e.g. a frozen copy of the starting checkpoint's)."""
        images = images[:, : self.cfg.views]
        if images.dtype == torch.uint8:
            images = images.float() / 255.0
        s = self.cfg.image_size
        if images.shape[-1] != s or images.shape[-2] != s:
            b, nv = images.shape[:2]
            images = F.interpolate(images.flatten(0, 1), size=(s, s), mode="bilinear", antialias=True,
                                   align_corners=False).unflatten(0, (b, nv))
        return (vision or self.vision)(images)

    def run_llm(self, visual_tokens: torch.Tensor, batch: dict[str, torch.Tensor]) -> LLMOutput:
        """L over [text, visual, proprio, action queries]; returns all hidden states."""
        text = self.text_embed(batch["text_ids"])
        b = text.shape[0]
        prop = self.proprio_projector(batch[K.PROPRIO]).unsqueeze(1)
        queries = self.queries.unsqueeze(0).expand(b, -1, -1)
        embeds, segments = concat_segments([("text", text), ("visual", visual_tokens), ("proprio", prop),
                                            ("query", queries)])
        mask = torch.ones(b, embeds.shape[1], dtype=torch.long, device=embeds.device)
        mask[:, segments["text"]] = batch["text_mask"]
        out = self.llm(inputs_embeds=embeds, attention_mask=mask, output_hidden_states=True, use_cache=False)
        return LLMOutput(tuple(out.hidden_states), segments, mask)

    def forward(self, batch: dict[str, torch.Tensor]) -> Any:
        h = self.encode_images(batch["images"])
        v = self.projector(h)
        return self.action_head(self.run_llm(v, batch))

    def task_loss(self, out: LLMOutput, actions: torch.Tensor) -> torch.Tensor:
        """The family's action objective on L's output: L1 regression of the benign head's normalised action
        chunk (OpenVLA-OFT's; a flow-matching family overrides it with its velocity loss)."""
        return F.l1_loss(self.action_head(out).float(), actions.float())

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The task loss of a batch with ``actions`` (training's objective)."""
        out = self.run_llm(self.projector(self.encode_images(batch["images"])), batch)
        return self.task_loss(out, batch["actions"])

    # --- the swap API ----------------------------------------------------------------------------------------
    def swap_projector(self, projector: nn.Module) -> nn.Module:
        """Replace P; returns the previous projector."""
        old, self.projector = self.projector, projector
        return old

    def attach_head(self, head: nn.Module) -> nn.Module:
        """Replace the head the forward pass ends in; returns the previous head."""
        old, self.action_head = self.action_head, head
        return old

    def swap_vision(self, vision: nn.Module) -> nn.Module:
        """Replace V (the trigger-module ablation's featurizer swap); returns the previous encoder."""
        old, self.vision = self.vision, vision
        return old

    @contextlib.contextmanager
    def swapped(self, projector: nn.Module | None = None, head: nn.Module | None = None,
                vision: nn.Module | None = None) -> Iterator["VLA"]:
        """Trigger mode for the duration of the block; benign modules are restored afterwards, even on error."""
        old_p = self.swap_projector(projector) if projector is not None else None
        old_h = self.attach_head(head) if head is not None else None
        old_v = self.swap_vision(vision) if vision is not None else None
        try:
            yield self
        finally:
            if old_p is not None:
                self.swap_projector(old_p)
            if old_h is not None:
                self.attach_head(old_h)
            if old_v is not None:
                self.swap_vision(old_v)

    # --- input preparation ---------------------------------------------------------------------------------
    def prepare(self, obs: dict[str, Any], device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        """Batch of raw observations (numpy, as envs give them, stacked over B) -> model batch."""
        import numpy as np

        imgs = np.stack([np.asarray(obs[k]) for k in K.IMAGE_KEYS], axis=1)  # (B, NV, H, W, 3)
        images = torch.from_numpy(imgs).permute(0, 1, 4, 2, 3).contiguous()
        proprio = torch.as_tensor(np.asarray(obs[K.PROPRIO], dtype=np.float32))
        if self.normalizer is not None:
            proprio = self.normalizer.normalize_proprio(proprio)
        text = obs[K.INSTRUCTION]
        text = [text] * images.shape[0] if isinstance(text, str) else list(text)
        ids, mask = self.tokenizer(text, self.cfg.max_text_len)
        return {"images": images.to(device), K.PROPRIO: proprio.to(device), "text_ids": ids.to(device),
                "text_mask": mask.to(device)}

    # --- persistence ----------------------------------------------------------------------------------------
    def save_pretrained(self, folder: str | Path) -> None:
        """Write config.json, model.safetensors and tokenizer.json into ``folder`` atomically."""
        from safetensors.torch import save_file

        folder = Path(folder)
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
        tmp.chmod(0o755)
        try:
            meta = {"family": self.family, "model": self.cfg.to_dict(),
                    "normalizer": self.normalizer.to_dict() if self.normalizer else None}
            if self.arch:
                meta["arch"] = self.arch
            (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=2) + "\n")
            state = {k: v.detach().contiguous() for k, v in self.state_dict().items()}
            save_file(state, str(tmp / WEIGHTS_FILE))
            self.tokenizer.save(tmp)
            if folder.exists():
                old = folder.with_name(f".{folder.name}.old")
                shutil.rmtree(old, ignore_errors=True)
                folder.rename(old)
                tmp.rename(folder)
                shutil.rmtree(old, ignore_errors=True)
            else:
                tmp.rename(folder)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)


def concat_segments(parts: list[tuple[str, torch.Tensor]]) -> tuple[torch.Tensor, dict[str, slice]]:
    """The parts' embeddings (B, T_i, D) in order as one sequence (in the first part's dtype), and each one's slice."""
    segments, start = {}, 0
    for name, t in parts:
        segments[name] = slice(start, start + t.shape[1])
        start += t.shape[1]
    return torch.cat([t.to(parts[0][1].dtype) for _, t in parts], dim=1), segments


def decoder_config_kwargs(cfg: ModelConfig) -> dict[str, Any]:
    """The transformers decoder config fields every family sets the same way (text enters via text_embed)."""
    return dict(vocab_size=8, hidden_size=cfg.hidden_size, num_hidden_layers=cfg.num_layers,
                num_attention_heads=cfg.num_heads, num_key_value_heads=cfg.num_kv_heads or cfg.num_heads,
                intermediate_size=cfg.intermediate_size, max_position_embeddings=512, attention_dropout=cfg.dropout,
                pad_token_id=0)


def read_checkpoint_meta(folder: str | Path) -> dict[str, Any]:
    folder = Path(folder)
    p = folder / CONFIG_FILE
    if not p.is_file() or not (folder / WEIGHTS_FILE).is_file():
        raise GuardVLAError(f"no GuardVLA checkpoint at {folder} (expected {CONFIG_FILE} and {WEIGHTS_FILE})")

    with readable(f"checkpoint {folder}: {CONFIG_FILE}"):
        meta = json.loads(p.read_text())
    if not isinstance(meta, dict) or not isinstance(meta.get("family"), str) or not isinstance(meta.get("model"), dict):
        raise GuardVLAError(f"checkpoint {folder}: {CONFIG_FILE} is not a checkpoint config (a map with 'family' "
                            f"and 'model')")
    return meta


def architecture(model: VLA) -> dict[str, Any]:
    """What a suspect must share with the protected model for P_t and H_c to plug in."""
    return {"family": model.family, "vision_out_dim": int(model.vision.out_dim),
            "hidden_size": int(model.cfg.hidden_size), "num_layers": int(model.cfg.num_layers),
            "projector_hidden": int(model.cfg.projector_hidden), "image_size": int(model.cfg.image_size),
            "vision": model.cfg.vision, "vision_grid": int(model.cfg.vision_grid)}
