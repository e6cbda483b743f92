"""Instruction tokenisation for the VLM: the checkpoint's own tokenizers, or bytes.

InstructBLIP tokenises an instruction twice: with the LM's tokenizer (LLaMA/Vicuna
SentencePiece-BPE, ``<s>`` prepended) for the language model, and with the Q-Former's BERT
WordPiece tokenizer (``[CLS] ... [SEP]``) for the instruction-aware Q-Former.

``load_tokenizer(ckpt_dir)`` uses, through the ``tokenizers`` library (no transformers):
  * ``ckpt_dir/tokenizer.json``                 -> LM tokens
  * ``ckpt_dir/qformer_tokenizer/tokenizer.json`` (or ``.../vocab.txt``) -> Q-Former tokens
and falls back to :mod:`hirt_jax.text` (byte-level) for a stream whose files are absent
(with a warning when a checkpoint directory was given, since the ids then do not match the
checkpoint's embedding tables).

Every output follows the project convention: int32 ``[B, L]``, right-padded with id 0, so
``mask = tokens != 0``. For Vicuna id 0 is ``<unk>`` (never emitted: byte fallback) and for
BERT id 0 is ``[PAD]``; a tokenizer that emits a real id 0 is refused rather than masked.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from hirt_jax import text as _text

PAD_ID = 0


class _HFTokenizer:
    """A ``tokenizers.Tokenizer`` producing the project's padded int32 arrays."""

    def __init__(self, tk, source: str):
        self._tk = tk
        self.source = source
        self.vocab_size = tk.get_vocab_size(with_added_tokens=True)
        zero = tk.id_to_token(0)
        self._zero_is_pad_like = zero in ("[PAD]", "<pad>", "<unk>", "<PAD>", "[UNK]")

    def __call__(self, texts: str | Sequence[str], max_len: int) -> np.ndarray:
        if isinstance(texts, str):
            texts = [texts]
        if max_len < 2:
            raise ValueError(f"max_len must be >= 2, got {max_len}")
        self._tk.no_padding()
        self._tk.enable_truncation(max_length=max_len)
        out = np.zeros((len(texts), max_len), np.int32)
        for i, enc in enumerate(self._tk.encode_batch([str(t) for t in texts])):
            ids = np.asarray(enc.ids, np.int64)
            if len(ids) > max_len:
                raise _text.TextTooLong(
                    f"instruction {texts[i]!r} needs {len(ids)} {self.source} tokens but the text "
                    f"length is {max_len} (set max_text_len >= {len(ids)})"
                )
            if (ids == PAD_ID).any() and not self._zero_is_pad_like:
                raise ValueError(
                    f"{self.source}: token id 0 ({self._tk.id_to_token(0)!r}) appears in "
                    f"{texts[i]!r}; it would be masked as padding (mask = tokens != 0)"
                )
            out[i, : len(ids)] = ids
        return out


class _ByteTokenizer:
    source = "hirt_jax.text (byte-level)"
    vocab_size = _text.VOCAB_SIZE

    def __call__(self, texts, max_len: int) -> np.ndarray:
        return _text.tokenize(texts, max_len)


class InstructionTokenizer:
    """``lm(texts, L)`` and ``qformer(texts, L)`` -> int32 ``[B, L]`` (pad 0)."""

    def __init__(self, lm=None, qformer=None):
        self.lm = lm if lm is not None else _ByteTokenizer()
        self.qformer = qformer if qformer is not None else _ByteTokenizer()

    @property
    def is_byte_level(self) -> bool:
        return isinstance(self.lm, _ByteTokenizer) and isinstance(self.qformer, _ByteTokenizer)

    def __call__(self, texts, max_len: int) -> dict[str, np.ndarray]:
        return {"lm": self.lm(texts, max_len), "qformer": self.qformer(texts, max_len)}

    def __repr__(self):
        return f"InstructionTokenizer(lm={self.lm.source}, qformer={self.qformer.source})"


def _load_json_tokenizer(path: Path):
    from tokenizers import Tokenizer

    return _HFTokenizer(Tokenizer.from_file(str(path)), str(path))


def _load_bert_vocab(path: Path):
    from tokenizers import BertWordPieceTokenizer

    return _HFTokenizer(BertWordPieceTokenizer(str(path), lowercase=True)._tokenizer, str(path))


def load_tokenizer(ckpt_dir: str | os.PathLike | None = None) -> InstructionTokenizer:
    """Tokenizers of an InstructBLIP checkpoint directory; byte-level where files are absent."""
    if ckpt_dir is None:
        return InstructionTokenizer()
    d = Path(ckpt_dir)
    lm = qf = None
    if (d / "tokenizer.json").is_file():
        lm = _load_json_tokenizer(d / "tokenizer.json")
    q = d / "qformer_tokenizer"
    if (q / "tokenizer.json").is_file():
        qf = _load_json_tokenizer(q / "tokenizer.json")
    elif (q / "vocab.txt").is_file():
        qf = _load_bert_vocab(q / "vocab.txt")
    missing = [n for n, t in (("tokenizer.json", lm), ("qformer_tokenizer/tokenizer.json", qf)) if t is None]
    if missing:
        warnings.warn(
            f"{d}: no {', '.join(missing)}; using the byte-level tokenizer "
            "(hirt_jax.text) for that stream — its ids do not match the checkpoint's "
            "pretrained embeddings",
            stacklevel=2,
        )
    return InstructionTokenizer(lm, qf)
