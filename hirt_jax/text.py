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


class TextTooLong(ValueError):
    """An instruction does not fit the model's text length (message is one line)."""


def n_tokens(text: str) -> int:
    """Tokens `tokenize` needs for `text` whole: BOS + utf-8 bytes + EOS."""
    return len(str(text).encode("utf-8")) + 2


def tokenize(texts: str | Sequence[str], max_len: int, truncate: bool = False) -> np.ndarray:
    """Tokenizes instructions.

    Args:
      texts: one string or a sequence of B strings (utf-8 encoded).
      max_len: L, the output length (>= 2).
      truncate: False (default): a text needing more than L tokens raises `TextTooLong`, so
        no instruction silently loses a word; True: cut it, keeping EOS last.
    Returns:
      int32 numpy array ``[B, L]``: BOS, bytes + 3, EOS, then PAD (0).
    """
    if isinstance(texts, str):
        texts = [texts]
    if max_len < 2:
        raise ValueError(f"max_len must be >= 2 (BOS + EOS), got {max_len}")
    out = np.zeros((len(texts), max_len), np.int32)
    for i, t in enumerate(texts):
        ids = [b + BYTE_OFFSET for b in str(t).encode("utf-8")]
        if len(ids) + 2 > max_len and not truncate:
            raise TextTooLong(
                f"instruction {str(t)!r} needs {len(ids) + 2} tokens but the text "
                f"length is {max_len} (set max_text_len >= {len(ids) + 2})"
            )
        ids = [BOS_ID] + ids[: max_len - 2] + [EOS_ID]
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
