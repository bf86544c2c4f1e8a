"""A byte-level BPE tokenizer trained locally on the instruction corpus and saved beside the model (no hub)."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import torch

from guardvla.config import GuardVLAError

PAD = "<pad>"
TOKENIZER_FILE = "tokenizer.json"


class InstructionTokenizer:
    def __init__(self, tok):
        self._tok = tok
        self.pad_id = tok.token_to_id(PAD)

    @classmethod
    def train(cls, corpus: Iterable[str], vocab_size: int = 512) -> "InstructionTokenizer":
        from tokenizers import ByteLevelBPETokenizer

        tok = ByteLevelBPETokenizer()
        tok.train_from_iterator(list(corpus), vocab_size=vocab_size, min_frequency=1, special_tokens=[PAD],
                                show_progress=False)
        return cls(tok._tokenizer)

    @property
    def vocab_size(self) -> int:
        return self._tok.get_vocab_size()

    def save(self, folder: Path) -> None:
        self._tok.save(str(Path(folder) / TOKENIZER_FILE))

    @classmethod
    def load(cls, folder: Path) -> "InstructionTokenizer":
        from tokenizers import Tokenizer

        path = Path(folder) / TOKENIZER_FILE
        if not path.is_file():
            raise GuardVLAError(f"no tokenizer at {path}")
        try:
            return cls(Tokenizer.from_file(str(path)))
        except Exception as e:  # the tokenizers library raises a bare Exception for every malformed file
            raise GuardVLAError(f"tokenizer {path} cannot be read: {str(e).splitlines()[0][:160]}") from None

    def __call__(self, texts: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Token ids (B, max_len) right-padded with PAD, and the attention mask (B, max_len)."""
        ids = torch.full((len(texts), max_len), self.pad_id, dtype=torch.long)
        mask = torch.zeros((len(texts), max_len), dtype=torch.long)
        for i, t in enumerate(texts):
            enc = self._tok.encode(t).ids[:max_len]
            ids[i, : len(enc)] = torch.tensor(enc, dtype=torch.long)
            mask[i, : len(enc)] = 1
        return ids, mask
