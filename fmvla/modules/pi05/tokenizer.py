"""Prompt tokenizers with one API: `encode(text, max_len) -> (ids, mask)`, padded to max_len.

`ByteTokenizer` is built in (the sim preset, vocab_size 259 = 3 specials + 256 bytes); `WordTokenizer` adds one
token per word of the sim tasks' instructions (an option of the sim preset: prompts ~5x shorter);
`SentencePieceTokenizer` wraps PaliGemma's local `tokenizer.model` (the pi05 preset). Both prepend BOS, as PaliGemma/openpi do, and
truncate text longer than max_len (openpi truncates too). A list of texts gives (B, max_len) tensors.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
from torch import Tensor

from fmvla.vocab import BYTE_VOCAB, NUM_SPECIAL, SIM_WORDS


class _PaddedEncoder:
    pad_id: int
    bos_id: int
    eos_id: int
    vocab_size: int

    def _ids(self, text: str) -> list[int]:
        raise NotImplementedError

    def encode(self, text: str | list[str], max_len: int) -> tuple[Tensor, Tensor]:
        """ids (max_len,) long and mask (max_len,) bool (True = real token); (B, max_len) for a list."""
        if not isinstance(max_len, int) or max_len < 1:
            raise ValueError(f"max_len must be a positive int, got {max_len!r}")
        if isinstance(text, (list, tuple)):
            pairs = [self.encode(t, max_len) for t in text]
            return torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])
        if not isinstance(text, str):
            raise TypeError(f"text must be a str or a list of str, got {type(text).__name__}")
        tokens = ([self.bos_id] + self._ids(text))[:max_len]
        ids = torch.full((max_len,), self.pad_id, dtype=torch.long)
        ids[: len(tokens)] = torch.tensor(tokens, dtype=torch.long)
        mask = torch.zeros(max_len, dtype=torch.bool)
        mask[: len(tokens)] = True
        return ids, mask


class ByteTokenizer(_PaddedEncoder):
    """UTF-8 bytes shifted by 3: pad = 0, bos = 1, eos = 2, byte b -> b + 3. vocab_size = 259."""

    pad_id, bos_id, eos_id = 0, 1, 2
    num_special = NUM_SPECIAL
    vocab_size = BYTE_VOCAB

    def _ids(self, text: str) -> list[int]:
        return [b + self.num_special for b in text.encode("utf-8")]

    def decode(self, ids) -> str:
        """Drops specials (and padding); invalid UTF-8 from truncation is replaced, not raised."""
        ids = ids.tolist() if isinstance(ids, Tensor) else list(ids)
        for i in ids:
            if not 0 <= i < self.vocab_size:
                raise ValueError(f"token id {i} outside ByteTokenizer's vocabulary [0, {self.vocab_size})")
        data = bytes(i - self.num_special for i in ids if i >= self.num_special)
        return data.decode("utf-8", errors="replace")


_PIECES = re.compile(r"\w+|[^\w\s]")


class WordTokenizer(ByteTokenizer):
    """The byte tokenizer plus one id per word of `words` (after the 259 byte ids). Text is split into words
    and punctuation marks; a piece in `words` is one token, any other is spelled in bytes after a space
    byte (so two unknown words stay two), and every text still encodes. Decoding puts one space between
    pieces."""

    def __init__(self, words: tuple[str, ...] = SIM_WORDS):
        if len(set(words)) != len(words):
            raise ValueError("WordTokenizer: words must be distinct")
        self.words = tuple(words)
        self.word_ids = {w: ByteTokenizer.vocab_size + i for i, w in enumerate(self.words)}
        self.vocab_size = ByteTokenizer.vocab_size + len(self.words)

    def _ids(self, text: str) -> list[int]:
        out = []
        for piece in _PIECES.findall(text):
            word = self.word_ids.get(piece)
            out.extend([word] if word is not None else super()._ids(" " + piece))
        return out

    def decode(self, ids) -> str:
        ids = ids.tolist() if isinstance(ids, Tensor) else list(ids)
        text, spelled = [], []
        for i in ids + [self.pad_id]:
            if not 0 <= i < self.vocab_size:
                raise ValueError(f"token id {i} outside WordTokenizer's vocabulary [0, {self.vocab_size})")
            if self.num_special <= i < ByteTokenizer.vocab_size:
                spelled.append(i)
                continue
            if spelled:
                text.append(super().decode(spelled))
                spelled = []
            if i >= ByteTokenizer.vocab_size:
                text.append(" " + self.words[i - ByteTokenizer.vocab_size])
        return "".join(text).strip()


class SentencePieceTokenizer(_PaddedEncoder):
    """A local SentencePiece model (PaliGemma's `tokenizer.model`: pad 0, eos 1, bos 2, 257152 pieces)."""

    def __init__(self, path: str | Path | None = None, *, model_proto: bytes | None = None):
        """From a local `tokenizer.model` file, or from its bytes (as a Stage-2 checkpoint stores them)."""
        import sentencepiece

        if model_proto is not None:
            self.path = path
            self.sp = sentencepiece.SentencePieceProcessor(model_proto=model_proto)
        else:
            path = Path(path)
            if not path.is_file():
                raise FileNotFoundError(f"SentencePiece model not found: {path}")
            self.path = path
            self.sp = sentencepiece.SentencePieceProcessor(model_file=str(path))
        self.vocab_size = self.sp.get_piece_size()
        self.bos_id = self.sp.bos_id()
        self.eos_id = self.sp.eos_id()
        if self.bos_id < 0:
            raise ValueError(f"{path} defines no BOS piece; PaliGemma prompts start with BOS")
        self.pad_id = self.sp.pad_id() if self.sp.pad_id() >= 0 else 0  # PaliGemma's pad is 0

    def _ids(self, text: str) -> list[int]:
        return self.sp.encode(text)

    def decode(self, ids) -> str:
        ids = ids.tolist() if isinstance(ids, Tensor) else list(ids)
        specials = {self.pad_id, self.bos_id, self.eos_id}
        return self.sp.decode([i for i in ids if i not in specials])
