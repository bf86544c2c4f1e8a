"""A suspect as verification sees it: four calls, no weights.

    architecture()                        the shapes the swap needs (the key checks them)
    reads_views()                         how many of the observation's camera views it reads (None: not said)
    act(images, proprio, instructions)    benign mode: an action chunk per observation (for SR)
    vision(images)                        V(x): vision features of the suspect's own preprocessing
    llm(visual_tokens, proprio, instr.)   L(i, v): the last hidden states for given visual tokens
    act_tokens(visual_tokens, proprio, instr.)   H_a(L(i, v)): the suspect's own actions for given visual tokens
                                          (the behaviour-level watermark's trigger mode, guard/behavior.py)

Images are uint8 (B, NV, H, W, 3) as envs give them, proprio is raw (the suspect normalises it with its own
statistics). :class:`LocalSuspect` runs these calls on a loaded model (it is what the audit server serves);
:class:`guardvla.audit.client.RemoteSuspect` sends them to a server. P_t and H_c never leave the verifier: trigger
mode is ``H_c(L(i, P_t(V(x))))`` with the two inner calls on the suspect's side.
"""

from __future__ import annotations

import abc
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from guardvla import constants as K
from guardvla.models import VLA, LLMOutput
from guardvla.models.base import architecture
from guardvla.training.augment import prepare_images


class Suspect(abc.ABC):
    @abc.abstractmethod
    def architecture(self) -> dict[str, Any]:
        """The protected model's interface fingerprint (guardvla.models.base.architecture)."""

    def reads_views(self) -> int | None:
        """How many of the observation's views (IMAGE_KEYS order) the suspect reads; the key's thresholds for
        that input (guard.key.suite_id) apply to it."""
        return None

    @abc.abstractmethod
    def act(self, images: np.ndarray, proprio: np.ndarray, instructions: list[str]) -> np.ndarray:
        """Unnormalised action chunks, float32 (B, chunk, ACTION_DIM)."""

    @abc.abstractmethod
    def vision(self, images: np.ndarray) -> torch.Tensor:
        """h = V(x), float32 (B, N, D_v)."""

    @abc.abstractmethod
    def llm(self, visual_tokens: torch.Tensor, proprio: np.ndarray, instructions: list[str]) -> LLMOutput:
        """L over [text, visual tokens, proprio, queries]; ``hidden_states`` holds the last layer only."""

    @abc.abstractmethod
    def act_tokens(self, visual_tokens: torch.Tensor, proprio: np.ndarray, instructions: list[str]) -> np.ndarray:
        """Unnormalised action chunks of the suspect's own head on L(i, v) for given visual tokens."""


def probe_views(suspect: Suspect, image_size: int, seed: int = 0) -> tuple[int, list[str]]:
    """How many camera views the suspect's vision call reads, measured (views are read in IMAGE_KEYS order: it
    reads k + 1 when changing view k changes its features), and a warning when that contradicts what it says
    (``reads_views``): the thresholds a key applies depend on it, so a suspect's word is not taken for it."""
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (2, len(K.IMAGE_KEYS), image_size, image_size, 3), dtype=np.uint8)
    base = suspect.vision(images)
    measured = 1
    for k in range(1, len(K.IMAGE_KEYS)):
        other = images.copy()
        other[:, k] = 255 - other[:, k]
        out = suspect.vision(other)
        if out.shape != base.shape or not torch.allclose(out, base, atol=1e-6):
            measured = k + 1
    said = suspect.reads_views()
    warn = [] if said in (None, measured) else [
        f"the suspect says it reads {said} camera view(s), but its vision features change with view {measured - 1}: "
        f"verified as reading {measured}"]
    return measured, warn


class LocalSuspect(Suspect):
    def __init__(self, model: VLA):
        if model.normalizer is None:
            raise ValueError("the model has no normaliser: it was not trained on a dataset")
        self.model = model.eval()

    def architecture(self) -> dict[str, Any]:
        return architecture(self.model)

    def reads_views(self) -> int:
        return int(self.model.cfg.views)

    def _chw(self, images: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 1, 4, 2, 3).contiguous()
        return prepare_images(self.model, x, False, 0.0, None)

    def _text(self, proprio: np.ndarray, instructions: list[str]) -> dict[str, torch.Tensor]:
        p = self.model.normalizer.normalize_proprio(torch.as_tensor(np.array(proprio, dtype=np.float32))).float()
        ids, mask = self.model.tokenizer(list(instructions), self.model.cfg.max_text_len)
        return {K.PROPRIO: p, "text_ids": ids, "text_mask": mask}

    @torch.no_grad()
    def act(self, images: np.ndarray, proprio: np.ndarray, instructions: list[str]) -> np.ndarray:
        chunk = self.model({"images": self._chw(images), **self._text(proprio, instructions)}).float()
        return self.model.normalizer.unnormalize_action(chunk).numpy().astype(np.float32)

    @torch.no_grad()
    def vision(self, images: np.ndarray) -> torch.Tensor:
        return self.model.encode_images(self._chw(images)).float()

    @torch.no_grad()
    def llm(self, visual_tokens: torch.Tensor, proprio: np.ndarray, instructions: list[str]) -> LLMOutput:
        out = self.model.run_llm(torch.as_tensor(visual_tokens).float(), self._text(proprio, instructions))
        return LLMOutput((out.last.float(),), out.segments, out.attention_mask)

    @torch.no_grad()
    def act_tokens(self, visual_tokens: torch.Tensor, proprio: np.ndarray, instructions: list[str]) -> np.ndarray:
        out = self.model.run_llm(torch.as_tensor(visual_tokens).float(), self._text(proprio, instructions))
        chunk = self.model.action_head(out).float()
        return self.model.normalizer.unnormalize_action(chunk).numpy().astype(np.float32)

    def visual_token_shape(self) -> tuple[int, int]:
        """(N, hidden_size): what ``llm`` accepts as visual tokens."""
        img = np.zeros((1, len(K.IMAGE_KEYS), self.model.cfg.image_size, self.model.cfg.image_size, 3), np.uint8)
        return int(self.vision(img).shape[1]), int(self.model.cfg.hidden_size)


@torch.no_grad()
def suspect_trigger_scores(suspect: Suspect, p_t: nn.Module, h_c: nn.Module, images: np.ndarray,
                           proprio: np.ndarray, instructions: list[str], chunk: int = 64) -> np.ndarray:
    """Trigger mode through the four calls: one watermark probability per query."""
    p_t, h_c = p_t.cpu().eval(), h_c.cpu().eval()
    out = []
    for s in range(0, len(images), chunk):
        h = suspect.vision(images[s : s + chunk])
        z = suspect.llm(p_t(h).float(), proprio[s : s + chunk], list(instructions[s : s + chunk]))
        out.append(torch.sigmoid(h_c(z).float()))
    return torch.cat(out).numpy() if out else np.zeros(0, np.float32)
