"""FAST action tokenization: DCT-II over time, scale, round, byte-level BPE (REFERENCE.md section 2).

An action chunk `(H, D)` (actions in about [-1, 1]) is transformed per action dimension by the
orthonormal DCT-II along time, multiplied by `scale`, rounded to integers, flattened
frequency-major (all dimensions of frequency 0 first), shifted by the smallest coefficient seen in
training so that every value is >= 0, written as one character per value and compressed by a
byte-level BPE trained with the Hugging Face `tokenizers` library. Decoding inverts every stage;
a malformed token sequence (unknown id, wrong number of coefficients, a character outside the
alphabet) decodes to a chunk of zeros and is reported as such. With `relaxed_decoding` (LeRobot's
pi0-FAST, `decode_actions_with_fast(relaxed_decoding=True)`), a wrong number of coefficients is
repaired instead: missing high-frequency coefficients are zeros, extra ones are cut.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.fft import dct, idct
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

from insight_core.errors import InsightError

TOKENIZER_FILE = "fast_tokenizer.json"
CONFIG_FILE = "fast_config.json"
# The widest shifted range of coefficient values per alphabet (unicode: below the surrogates U+D800).
MAX_UNICODE_RANGE = 0xD7FF
ALPHABETS = {"byte": 255, "unicode": MAX_UNICODE_RANGE}


@dataclass(frozen=True)
class FastConfig:
    """The fixed, non-learned part of a FAST tokenizer."""

    # Steps per action chunk.
    horizon: int = 10
    # Action dimensions per step.
    action_dim: int = 4
    # DCT coefficients are multiplied by this before rounding (FAST's default).
    scale: float = 10.0
    # Smallest rounded coefficient representable; smaller ones are clipped to it.
    min_token: int = -64
    # Largest rounded coefficient representable; larger ones are clipped to it.
    max_token: int = 64
    # BPE vocabulary size asked of the trainer (FAST's default; small corpora stop earlier).
    vocab_size: int = 1024
    # A merge must occur this often in the corpus (FAST's default).
    min_frequency: int = 2
    # How many characters the coefficients may span: "byte" (at most 256, the default build) or
    # "unicode" (FAST's own mapping, one character per value for any range up to MAX_UNICODE_RANGE,
    # the byte-level BPE then seeing UTF-8 bytes), for finer quantisation.
    alphabet: str = "byte"
    # What a wrong number of coefficients does: False, strict as FAST's own `decode` and openpi's
    # (a chunk of zeros, `failed`); True, relaxed as LeRobot's pi0-FAST (pad with zero coefficients
    # or cut to `horizon * action_dim`, `repaired`). Unknown ids and characters outside the
    # alphabet fail either way.
    relaxed_decoding: bool = False

    def __post_init__(self) -> None:
        for name in ("horizon", "action_dim", "vocab_size", "min_frequency"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InsightError(name, "an integer >= 1", value)
        if not self.scale > 0:
            raise InsightError("scale", "a number > 0", self.scale)
        if self.alphabet not in ALPHABETS:
            raise InsightError("alphabet", f"one of {list(ALPHABETS)}", self.alphabet)
        if not isinstance(self.relaxed_decoding, bool):
            raise InsightError("relaxed_decoding", "true or false", self.relaxed_decoding)
        # "byte": values become characters 0..255; "unicode": any character below the surrogates.
        span = ALPHABETS[self.alphabet]
        if not self.min_token < self.max_token or self.max_token - self.min_token > span:
            raise InsightError("max_token", f"min_token < max_token <= min_token + {span} "
                               f"(min_token = {self.min_token}, alphabet {self.alphabet})", self.max_token)


@dataclass(frozen=True)
class Decoded:
    """One decoded token sequence."""

    actions: np.ndarray  # (H, D) float32; zeros when `failed`
    failed: bool  # True when the sequence was malformed
    repaired: bool = False  # relaxed decoding padded or cut the coefficients (never with `failed`)


class FastTokenizer:
    """A trained FAST tokenizer: `encode(chunk) -> ids`, `decode(ids) -> Decoded`."""

    def __init__(self, config: FastConfig, bpe: Tokenizer):
        self.config = config
        self.bpe = bpe

    @property
    def vocab_size(self) -> int:
        return self.bpe.get_vocab_size()

    # -- the lossy, invertible numeric part ---------------------------------------------------
    def coefficients(self, chunk: np.ndarray) -> np.ndarray:
        """Rounded, clipped DCT coefficients `(H * D,)` int, frequency-major."""
        c = self.config
        a = np.asarray(chunk, dtype=np.float64)
        if a.shape != (c.horizon, c.action_dim):
            raise InsightError("chunk", f"shape ({c.horizon}, {c.action_dim})", f"shape {a.shape}")
        coeff = np.rint(dct(a, type=2, axis=0, norm="ortho") * c.scale)  # (H, D)
        return np.clip(coeff, c.min_token, c.max_token).astype(np.int64).reshape(-1)

    def _text(self, chunk: np.ndarray) -> str:
        shifted = self.coefficients(chunk) - self.config.min_token  # (H*D,) in 0..max_token - min_token
        return "".join(chr(int(v)) for v in shifted)

    # -- public API -------------------------------------------------------------------------
    def encode(self, chunk: np.ndarray) -> list[int]:
        """FAST token ids of one chunk `(H, D)`."""
        return list(self.bpe.encode(self._text(chunk)).ids)

    def decode(self, ids: Iterable[int]) -> Decoded:
        """Invert `encode`; malformed sequences give zeros and `failed=True` (or, relaxed, a wrong
        number of coefficients is padded or cut and the result is `repaired`)."""
        c = self.config
        zeros = np.zeros((c.horizon, c.action_dim), dtype=np.float32)
        ids = [int(i) for i in ids]
        if not ids or any(not 0 <= i < self.vocab_size for i in ids):
            return Decoded(zeros, True)
        text = self.bpe.decode(ids, skip_special_tokens=False)
        values = np.array([ord(ch) for ch in text], dtype=np.int64)
        n = c.horizon * c.action_dim
        if not values.size or (values > c.max_token - c.min_token).any():
            return Decoded(zeros, True)
        repaired = values.size != n
        if repaired and not c.relaxed_decoding:
            return Decoded(zeros, True)
        if repaired:  # shifted value -min_token is the coefficient 0
            values = np.pad(values[:n], (0, max(0, n - values.size)), constant_values=-c.min_token)
        coeff = (values + c.min_token).reshape(c.horizon, c.action_dim) / c.scale  # (H, D)
        return Decoded(idct(coeff, type=2, axis=0, norm="ortho").astype(np.float32), False, repaired)

    # -- training and files ------------------------------------------------------------------
    @classmethod
    def train(cls, chunks: Iterable[np.ndarray], config: FastConfig | None = None) -> FastTokenizer:
        """Fit the BPE on action chunks `(H, D)` (e.g. the demonstrations')."""
        config = config or FastConfig()
        bpe = Tokenizer(models.BPE())
        # Byte-level: every value is one byte; no regex split, so merges may span any values.
        bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
        bpe.decoder = decoders.ByteLevel()
        trainer = trainers.BpeTrainer(
            vocab_size=config.vocab_size,
            min_frequency=config.min_frequency,
            show_progress=False,
            special_tokens=[],
            initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        )
        unfitted = cls(config, bpe)
        bpe.train_from_iterator((unfitted._text(ch) for ch in chunks), trainer=trainer)
        return cls(config, bpe)

    def save(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.bpe.save(str(folder / TOKENIZER_FILE))
        from insight_core.config_io import to_dict

        (folder / CONFIG_FILE).write_text(json.dumps(to_dict(self.config), indent=2) + "\n")

    @classmethod
    def load(cls, folder: str | Path) -> FastTokenizer:
        from insight_core.config_io import from_dict

        folder = Path(folder)
        try:
            config = from_dict(FastConfig, json.loads((folder / CONFIG_FILE).read_text()), CONFIG_FILE)
            bpe = Tokenizer.from_file(str(folder / TOKENIZER_FILE))
        except (OSError, ValueError) as e:
            raise InsightError("tokenizer", f"a FAST tokenizer folder with {CONFIG_FILE} and "
                               f"{TOKENIZER_FILE}", f"{folder}: {e}") from None
        return cls(config, bpe)
