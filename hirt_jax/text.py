"""Byte-level instruction tokenizer (no download, no vocabulary file).

Token ids: ``PAD_ID = 0``, ``BOS_ID = 1``, ``EOS_ID = 2``, byte ``b`` -> ``b + 3``.
``VOCAB_SIZE = 259``. Padding is on the right, so ``mask = tokens != 0``.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

PAD_ID = 0
BOS_ID = 1
EOS_ID = 2
BYTE_OFFSET = 3
VOCAB_SIZE = 256 + BYTE_OFFSET


def tokenize(texts: str | Sequence[str], max_len: int) -> np.ndarray:
    """Tokenizes instructions.

    Args:
      texts: one string or a sequence of B strings (utf-8 encoded).
      max_len: L, the output length (>= 2). Longer texts are truncated, keeping EOS last.
    Returns:
      int32 numpy array ``[B, L]``: BOS, bytes + 3, EOS, then PAD (0).
    """
    if isinstance(texts, str):
        texts = [texts]
    if max_len < 2:
        raise ValueError(f"max_len must be >= 2 (BOS + EOS), got {max_len}")
    out = np.zeros((len(texts), max_len), np.int32)
    for i, t in enumerate(texts):
        ids = [b + BYTE_OFFSET for b in str(t).encode("utf-8")][: max_len - 2]
        ids = [BOS_ID] + ids + [EOS_ID]
        out[i, : len(ids)] = ids
    return out


def detokenize(tokens) -> list[str]:
    """Inverse of :func:`tokenize`: int ``[B, L]`` -> list of B strings (specials dropped)."""
    tokens = np.asarray(tokens)
    if tokens.ndim == 1:
        tokens = tokens[None]
    res = []
    for row in tokens:
        bs = bytes(int(t) - BYTE_OFFSET for t in row if t >= BYTE_OFFSET)
        res.append(bs.decode("utf-8", errors="replace"))
    return res
