"""Binary secret messages: parsing, the owner's secret, and noise secrets for the noise model.

A message is a tuple of 0/1 ints of a fixed length (default 6, the paper's). Noise secrets are drawn from the
message space minus the owner's secret, at least ``min_hamming`` bits away from it and, where a carrier gives a
similarity (the warp's field cosine), at most ``max_similarity`` similar to the owner's embedding.
"""

from __future__ import annotations

import itertools
from typing import Callable, Sequence

import numpy as np

from guardvla.config import ConfigError

Message = tuple[int, ...]


def parse_message(message: str | Sequence[int], bits: int) -> Message:
    """'011001' or [0, 1, 1, 0, 0, 1] -> (0, 1, 1, 0, 0, 1); one-line errors on wrong length or symbols."""
    if isinstance(message, str):
        if any(c not in "01" for c in message):
            raise ConfigError(f"message {message!r} must be a string of 0s and 1s")
        m = tuple(int(c) for c in message)
    else:
        m = tuple(int(v) for v in message)
        if any(v not in (0, 1) for v in m):
            raise ConfigError(f"message {list(message)} must hold only 0s and 1s")
    if len(m) != bits:
        raise ConfigError(f"message {''.join(map(str, m))!r} has {len(m)} bits, the carrier expects {bits}")
    return m


def to_string(m: Message) -> str:
    return "".join(str(b) for b in m)


def hamming(a: Message, b: Message) -> int:
    return sum(x != y for x, y in zip(a, b))


def message_space(bits: int) -> list[Message]:
    return [tuple(m) for m in itertools.product((0, 1), repeat=bits)]


def eligible_noise_secrets(owner: Message, min_hamming: int = 1,
                           similarity: Callable[[Message, Message], float] | None = None,
                           max_similarity: float = 1.0) -> list[Message]:
    """Messages allowed for the noise model: not the owner's, far enough in bits and (optionally) in embedding."""
    out = []
    for m in message_space(len(owner)):
        if m == owner or hamming(m, owner) < min_hamming:
            continue
        if similarity is not None and similarity(m, owner) > max_similarity:
            continue
        out.append(m)
    if not out:
        raise ConfigError(f"no noise secret is at least {min_hamming} bits from {to_string(owner)!r}"
                          + (f" with similarity <= {max_similarity}" if similarity else ""))
    return out


def sample_noise_secrets(pool: list[Message], n: int, rng: np.random.Generator) -> list[Message]:
    """``n`` secrets drawn uniformly (with replacement) from the eligible pool: one per observation."""
    idx = rng.integers(0, len(pool), size=n)
    return [pool[i] for i in idx]
