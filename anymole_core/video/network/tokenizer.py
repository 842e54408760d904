"""CLIP byte-level BPE tokenizer, reproducing open_clip 2.22 ``tokenize`` id for id.

DynamiCrafter's text encoder was trained on these ids, so any deviation (cleaning, case, truncation)
changes the conditioning. The vocabulary ships as package data (``data/bpe_simple_vocab_16e6.txt.gz``,
MIT licence alongside) so the tokenizer works offline after a plain install.
"""

from __future__ import annotations

import gzip
import html
from functools import lru_cache
from importlib import resources
from typing import Iterable, Sequence

import ftfy
import regex
import torch

SOT_ID = 49406
EOT_ID = 49407
CONTEXT_LENGTH = 77
VOCAB_FILE = "bpe_simple_vocab_16e6.txt.gz"
_N_MERGES = 49152 - 256 - 2  # merges used by CLIP: vocab 49408 = 2*256 bytes + merges + 2 specials
_SPECIALS = ("<start_of_text>", "<end_of_text>")


@lru_cache(maxsize=1)
def byte_to_unicode() -> dict[int, str]:
    """Reversible map from the 256 byte values to printable unicode characters (GPT-2/CLIP scheme)."""
    keep = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    table: dict[int, str] = {b: chr(b) for b in keep}
    extra = 0
    for b in range(256):
        if b not in table:
            table[b] = chr(256 + extra)
            extra += 1
    # Order matters for the vocabulary ids: the printable bytes first, then the remapped ones.
    return {b: table[b] for b in keep + [b for b in range(256) if b not in keep]}


def clean_text(text: str) -> str:
    """open_clip's basic_clean + whitespace_clean + lower()."""
    text = ftfy.fix_text(text)
    text = html.unescape(html.unescape(text))
    text = text.strip()
    text = regex.sub(r"\s+", " ", text).strip()
    return text.lower()


class ClipTokenizer:
    """BPE encoder with the CLIP vocabulary; ``__call__`` gives the padded [N, 77] id tensor."""

    def __init__(self, merges_text: str):
        lines = merges_text.split("\n")[1 : _N_MERGES + 1]
        merges = [tuple(line.split()) for line in lines]
        b2u = byte_to_unicode()
        vocab = list(b2u.values())
        vocab = vocab + [v + "</w>" for v in vocab]
        vocab.extend("".join(m) for m in merges)
        vocab.extend(_SPECIALS)
        self.encoder: dict[str, int] = {tok: i for i, tok in enumerate(vocab)}
        self.ranks: dict[tuple[str, str], int] = {m: i for i, m in enumerate(merges)}
        self.byte_encoder = b2u
        self._cache: dict[str, str] = {s: s for s in _SPECIALS}
        specials = "|".join(_SPECIALS)
        self.pattern = regex.compile(
            specials + r"""|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""", regex.IGNORECASE
        )
        self.sot_id = self.encoder[_SPECIALS[0]]
        self.eot_id = self.encoder[_SPECIALS[1]]
        assert (self.sot_id, self.eot_id) == (SOT_ID, EOT_ID), "unexpected vocabulary file"

    def _bpe(self, token: str) -> str:
        """Merge the lowest-ranked adjacent pair until no known pair is left; returns space-joined pieces."""
        cached = self._cache.get(token)
        if cached is not None:
            return cached
        word = list(token[:-1]) + [token[-1] + "</w>"]
        while len(word) > 1:
            best = None
            best_rank = None
            for pair in zip(word[:-1], word[1:]):
                r = self.ranks.get(pair)
                if r is not None and (best_rank is None or r < best_rank):
                    best, best_rank = pair, r
            if best is None:
                break
            merged: list[str] = []
            i = 0
            while i < len(word):
                if i < len(word) - 1 and word[i] == best[0] and word[i + 1] == best[1]:
                    merged.append(best[0] + best[1])
                    i += 2
                else:
                    merged.append(word[i])
                    i += 1
            word = merged
        out = " ".join(word)
        self._cache[token] = out
        return out

    def encode(self, text: str) -> list[int]:
        """Token ids of one text, without start/end markers."""
        ids: list[int] = []
        for piece in self.pattern.findall(clean_text(text)):
            mapped = "".join(self.byte_encoder[b] for b in piece.encode("utf-8"))
            ids.extend(self.encoder[p] for p in self._bpe(mapped).split(" "))
        return ids

    def __call__(self, texts: str | Sequence[str], context_length: int = CONTEXT_LENGTH) -> torch.Tensor:
        """[N, context_length] int64: SOT + ids + EOT, zero padded; too long -> cut, last id forced to EOT."""
        if isinstance(texts, str):
            texts = [texts]
        out = torch.zeros(len(texts), context_length, dtype=torch.long)
        for row, text in enumerate(texts):
            ids = [self.sot_id] + self.encode(text) + [self.eot_id]
            if len(ids) > context_length:
                ids = ids[:context_length]
                ids[-1] = self.eot_id
            out[row, : len(ids)] = torch.tensor(ids, dtype=torch.long)
        return out


def _read_vocab() -> str:
    data = resources.files("anymole_core.video").joinpath("data", VOCAB_FILE).read_bytes()
    return gzip.decompress(data).decode("utf-8")


@lru_cache(maxsize=1)
def get_tokenizer() -> ClipTokenizer:
    """The shared tokenizer (vocabulary parsed once per process)."""
    return ClipTokenizer(_read_vocab())


def tokenize(texts: str | Iterable[str], context_length: int = CONTEXT_LENGTH) -> torch.Tensor:
    """open_clip.tokenize equivalent: [N, 77] int64."""
    if not isinstance(texts, str):
        texts = list(texts)
    return get_tokenizer()(texts, context_length)
