"""The FAST tokenizer: round trip within the rounding error, malformed sequences detected."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

NO_SIM = "the sim extra is not installed (pip install 'insight-sidecar[sim]')"

pytest.importorskip("tokenizers", reason=NO_SIM)

from scipy.fft import dct, idct  # noqa: E402

from insight_sim.fast import FastConfig, FastTokenizer  # noqa: E402


def smooth_chunks(n: int, seed: int) -> list[np.ndarray]:
    """Action-like chunks (10, 4): a random start plus a random drift, clipped to [-1, 1]."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, 10)[:, None]
    return [np.clip(rng.uniform(-1, 1, (1, 4)) + rng.normal(0, 0.5, (1, 4)) * t, -1, 1) for _ in range(n)]


@pytest.fixture(scope="module")
def tok() -> FastTokenizer:
    return FastTokenizer.train(smooth_chunks(600, 0), FastConfig(vocab_size=512))


def test_round_trip_equals_the_rounded_dct_and_stays_within_the_rounding_error(tok: FastTokenizer) -> None:
    scale = tok.config.scale
    for chunk in smooth_chunks(50, 1):
        decoded = tok.decode(tok.encode(chunk))
        assert not decoded.failed
        # The oracle: FAST's numeric stages written out with scipy directly.
        oracle = idct(np.rint(dct(chunk, axis=0, norm="ortho") * scale) / scale, axis=0, norm="ortho")
        np.testing.assert_allclose(decoded.actions, oracle, atol=1e-6)
        # Orthonormal DCT: per-value error is at most the coefficient error's norm.
        assert np.abs(decoded.actions - chunk).max() <= 0.5 / scale * np.sqrt(chunk.shape[0]) + 1e-6


def test_bpe_compresses_the_forty_coefficients(tok: FastTokenizer) -> None:
    lengths = [len(tok.encode(c)) for c in smooth_chunks(100, 2)]
    assert max(lengths) < 40  # 40 coefficients, fewer tokens


@pytest.mark.parametrize(
    "mangle",
    [
        lambda ids: ids[:-1],  # truncated: too few coefficients
        lambda ids: ids + ids[-1:],  # one token too many: too many coefficients
        lambda ids: [],  # nothing generated
        lambda ids: ids[:1] + [10**6],  # an id outside the vocabulary
        lambda ids: [-1, *ids[1:]],  # a negative id
    ],
)
def test_malformed_sequences_decode_to_zeros_and_are_flagged(tok: FastTokenizer, mangle) -> None:
    chunk = smooth_chunks(1, 3)[0]
    decoded = tok.decode(mangle(tok.encode(chunk)))
    assert decoded.failed
    assert decoded.actions.shape == (10, 4)
    assert not decoded.actions.any()


def test_character_outside_the_alphabet_is_malformed() -> None:
    # A narrow alphabet (-4..4, shifted 0..8): the byte-level BPE can still spell any byte.
    cfg = FastConfig(min_token=-4, max_token=4, vocab_size=300)
    tok = FastTokenizer.train([np.zeros((10, 4))] * 5, cfg)
    ids = tok.encode(np.zeros((10, 4)))
    assert not tok.decode(ids).failed
    # Same length in values (40) but one value outside the alphabet.
    text = tok.bpe.decode(ids)
    bad = tok.bpe.encode(text[:-1] + chr(cfg.max_token - cfg.min_token + 5)).ids
    assert tok.decode(bad).failed


def test_values_beyond_the_range_are_clipped() -> None:
    tok = FastTokenizer.train(smooth_chunks(50, 4), FastConfig(min_token=-8, max_token=8, vocab_size=300))
    big = np.full((10, 4), 1.0)  # DC coefficient sqrt(10) * 10 = 31.6 > 8
    coeff = tok.coefficients(big)
    assert coeff.max() == 8
    assert not tok.decode(tok.encode(big)).failed


def test_save_and_load_give_the_same_tokens(tok: FastTokenizer, tmp_path: Path) -> None:
    tok.save(tmp_path)
    again = FastTokenizer.load(tmp_path)
    for chunk in smooth_chunks(20, 5):
        assert again.encode(chunk) == tok.encode(chunk)
    assert again.config == tok.config


def test_bad_config_and_bad_chunk_are_refused(tok: FastTokenizer) -> None:
    with pytest.raises(ValueError, match="max_token"):
        FastConfig(min_token=-200, max_token=200)
    with pytest.raises(ValueError, match="chunk"):
        tok.encode(np.zeros((9, 4)))


def _values(tok: FastTokenizer, ids: list[int]) -> np.ndarray:
    """The rounded coefficients a token sequence spells (any length)."""
    return np.array([ord(ch) for ch in tok.bpe.decode(ids)], dtype=np.int64) + tok.config.min_token


def _oracle(values: np.ndarray, cfg: FastConfig) -> np.ndarray:
    """LeRobot's relaxed rule written out: pad with zero coefficients or cut to H * D, then invert."""
    n = cfg.horizon * cfg.action_dim
    fixed = np.concatenate([values[:n], np.zeros(max(0, n - values.size))])
    return idct(fixed.reshape(cfg.horizon, cfg.action_dim) / cfg.scale, axis=0, norm="ortho")


@pytest.mark.parametrize("mangle", [lambda ids: ids[:-1], lambda ids: ids[: len(ids) // 2],
                                    lambda ids: ids + ids[-2:]])
def test_relaxed_decoding_pads_or_cuts_the_coefficients_and_says_so(tok: FastTokenizer, mangle) -> None:
    relaxed = FastTokenizer(FastConfig(vocab_size=512, relaxed_decoding=True), tok.bpe)
    ids = mangle(tok.encode(smooth_chunks(1, 6)[0]))
    assert tok.decode(ids).failed  # strict, as before
    decoded = relaxed.decode(ids)
    assert not decoded.failed and decoded.repaired
    np.testing.assert_allclose(decoded.actions, _oracle(_values(tok, ids), relaxed.config), atol=1e-6)


def test_relaxed_decoding_leaves_a_good_sequence_alone_and_still_refuses_garbage(tok: FastTokenizer) -> None:
    relaxed = FastTokenizer(FastConfig(vocab_size=512, relaxed_decoding=True), tok.bpe)
    ids = tok.encode(smooth_chunks(1, 7)[0])
    same, strict = relaxed.decode(ids), tok.decode(ids)
    assert not same.failed and not same.repaired and not strict.repaired
    np.testing.assert_array_equal(same.actions, strict.actions)
    for bad in ([], ids[:1] + [10**6], [-1, *ids[1:]]):
        decoded = relaxed.decode(bad)
        assert decoded.failed and not decoded.repaired and not decoded.actions.any()
    with pytest.raises(ValueError, match="relaxed_decoding"):
        FastConfig(relaxed_decoding="yes")


def test_relaxed_decoding_still_refuses_a_character_outside_the_alphabet() -> None:
    cfg = FastConfig(min_token=-4, max_token=4, vocab_size=300, relaxed_decoding=True)
    tok = FastTokenizer.train([np.zeros((10, 4))] * 5, cfg)
    bad = tok.bpe.encode(tok.bpe.decode(tok.encode(np.zeros((10, 4))))[:-3] + chr(20)).ids
    assert tok.decode(bad).failed
