"""`insight sim build --profile pi0fast-like`: FAST's wide alphabet, cached decoding, replanning,
length-bucketed behaviour cloning, and a tiny build of the profile end to end (real Meta-World).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

NO_SIM = "the sim extra is not installed (pip install 'insight-sidecar[sim]')"

pytest.importorskip("tokenizers", reason=NO_SIM)

from insight_core.contract import DEFAULT_CONTRACT  # noqa: E402
from insight_core.errors import InsightError  # noqa: E402
from insight_sim.agent import Agent  # noqa: E402
from insight_sim.bc import BCConfig, train_policy  # noqa: E402
from insight_sim.build import PI0FAST_LIKE, PROFILES, SMALL_PROFILES, BuildConfig  # noqa: E402
from insight_sim.demos import Demonstrations  # noqa: E402
from insight_sim.fast import FastConfig, FastTokenizer  # noqa: E402
from insight_sim.policy_model import ActionTokenPolicy, PolicyConfig  # noqa: E402


def smooth_chunks(n: int, seed: int, horizon: int = 30) -> list[np.ndarray]:
    """Action-like chunks (H, 4): a start, a drift and a slow wave, clipped to [-1, 1]."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, horizon)[:, None]
    out = []
    for _ in range(n):
        wave = rng.normal(0, 0.3, (1, 4)) * np.sin(2 * np.pi * rng.uniform(0.5, 2.0) * t + rng.uniform(0, 6))
        out.append(np.clip(rng.uniform(-1, 1, (1, 4)) + rng.normal(0, 0.5, (1, 4)) * t + wave, -1, 1))
    return out


@pytest.fixture(scope="module")
def profile_tok() -> FastTokenizer:
    return FastTokenizer.train(smooth_chunks(600, 0), PI0FAST_LIKE.fast_config())


def test_the_profile_quantises_finer_into_tens_of_tokens_and_round_trips(profile_tok: FastTokenizer) -> None:
    cfg = profile_tok.config
    assert (cfg.horizon, cfg.scale, cfg.alphabet) == (30, 40.0, "unicode")
    assert cfg.max_token - cfg.min_token > 255  # wider than one byte: FAST's one character per value
    chunks = smooth_chunks(100, 1)
    lengths = [len(profile_tok.encode(c)) for c in chunks]
    assert 30 <= np.median(lengths) <= PI0FAST_LIKE.max_fast_tokens
    coarse = FastTokenizer.train(smooth_chunks(600, 0), dataclasses.replace(cfg, scale=10.0, alphabet="byte",
                                                                            min_token=-64, max_token=64))
    assert np.median([len(coarse.encode(c)) for c in chunks]) < np.median(lengths)
    for chunk in chunks:
        decoded = profile_tok.decode(profile_tok.encode(chunk))
        assert not decoded.failed
        assert np.abs(decoded.actions - chunk).max() <= 0.5 / cfg.scale * np.sqrt(cfg.horizon) + 1e-6


def test_a_malformed_wide_alphabet_sequence_decodes_to_zeros_when_strict(profile_tok: FastTokenizer) -> None:
    strict = FastTokenizer(dataclasses.replace(profile_tok.config, relaxed_decoding=False), profile_tok.bpe)
    ids = profile_tok.encode(smooth_chunks(1, 2)[0])
    for bad in (ids[:-1], ids + ids[-1:], ids[1:]):
        decoded = strict.decode(bad)
        assert decoded.failed and not decoded.actions.any() and decoded.actions.shape == (30, 4)
    for bad in (ids[:-1], ids + ids[-1:]):  # the profile's relaxed rule repairs a wrong count
        decoded = profile_tok.decode(bad)
        assert decoded.repaired and not decoded.failed and decoded.actions.shape == (30, 4)


def test_the_byte_alphabet_still_refuses_a_wide_range_and_an_unknown_alphabet_is_named() -> None:
    with pytest.raises(InsightError, match="max_token"):
        FastConfig(min_token=-256, max_token=256)
    FastConfig(min_token=-256, max_token=256, alphabet="unicode")
    with pytest.raises(InsightError, match="alphabet"):
        FastConfig(alphabet="utf-16")


def _policy(cached: bool, execute_steps: int = 0, max_fast_tokens: int = 40) -> ActionTokenPolicy:
    torch.manual_seed(0)
    cfg = PolicyConfig(fast_vocab=300, d_model=32, n_layers=2, d_ff=64, max_fast_tokens=max_fast_tokens,
                       cached_decoding=cached, execute_steps=execute_steps)
    return ActionTokenPolicy(cfg).eval()


def test_cached_decoding_generates_what_the_full_recomputation_generates() -> None:
    plain, cached = _policy(False), _policy(True)
    cached.load_state_dict(plain.state_dict())
    for seed in range(4):
        obs = torch.from_numpy(np.random.default_rng(seed).normal(size=39).astype(np.float32))
        task = torch.tensor(seed % 4)
        ids_a, logits_a = plain.generate(obs, task)
        ids_b, logits_b = cached.generate(obs, task)
        assert ids_a == ids_b
        assert len(ids_a) == plain.config.max_new_tokens or ids_a[-1] == plain.config.eos_id
        finite = torch.isfinite(logits_a)
        assert torch.equal(finite, torch.isfinite(logits_b))
        torch.testing.assert_close(logits_a[finite], logits_b[finite], rtol=1e-4, atol=1e-4)


def test_a_replanning_policy_executes_only_the_first_actions_of_its_chunk() -> None:
    tok = FastTokenizer.train(smooth_chunks(200, 3), PI0FAST_LIKE.fast_config())
    model = ActionTokenPolicy(PolicyConfig(fast_vocab=tok.vocab_size, d_model=32, n_layers=1, d_ff=64,
                                           max_fast_tokens=8, execute_steps=10, cached_decoding=True)).eval()
    out = Agent(model, tok).act(np.zeros(39, dtype=np.float32), 0)
    assert out.chunk.shape == (10, 4)  # of a (30, 4) chunk (zeros: an untrained policy fails to decode)
    with pytest.raises(InsightError, match="execute_steps"):
        PolicyConfig(fast_vocab=300, execute_steps=-1)
    with pytest.raises(InsightError, match="execute_steps"):
        BuildConfig(horizon=10, execute_steps=11)
    with pytest.raises(InsightError, match="profile"):
        BuildConfig(profile="pi0")


def test_bucketed_behaviour_cloning_trims_padding_and_is_deterministic() -> None:
    chunks = np.stack(smooth_chunks(120, 4))
    rng = np.random.default_rng(0)
    demos = Demonstrations(rng.normal(size=(120, 39)).astype(np.float32), np.arange(120) % 4,
                           chunks.astype(np.float32), np.arange(120), 1.0)
    tok = FastTokenizer.train(chunks, PI0FAST_LIKE.fast_config())
    shape = PolicyConfig(fast_vocab=tok.vocab_size, d_model=32, n_layers=1, d_ff=64, max_fast_tokens=128)
    bc = BCConfig(steps=12, batch_size=8, seed=3, bucketed=True)
    first, record = train_policy(demos, tok, bc, shape)
    again, _ = train_policy(demos, tok, bc, shape)
    for name, tensor in first.state_dict().items():
        torch.testing.assert_close(tensor, again.state_dict()[name], rtol=0, atol=0)
    longest = max(len(tok.encode(c)) for c in chunks) + 5
    assert record["mean_batch_length"] < longest
    _, plain = train_policy(demos, tok, dataclasses.replace(bc, bucketed=False), shape)
    assert "mean_batch_length" not in plain  # the default build's record is unchanged


def test_the_default_profile_is_the_default_build() -> None:
    assert PROFILES["default"] == BuildConfig()
    assert BuildConfig().fast_config() == FastConfig()
    assert not FastConfig().relaxed_decoding and PI0FAST_LIKE.fast_config().relaxed_decoding
    assert SMALL_PROFILES["pi0fast-like"].fast_config() == PI0FAST_LIKE.fast_config()


def test_a_step_with_too_few_action_tokens_is_repaired_not_zeroed(profile_tok: FastTokenizer) -> None:
    shape = PolicyConfig(fast_vocab=profile_tok.vocab_size, d_model=32, n_layers=1, d_ff=64)
    model = ActionTokenPolicy(shape)
    agent, c = Agent(model, profile_tok), model.config
    fast = profile_tok.encode(smooth_chunks(1, 5)[0])
    whole = agent.parse([*c.prefix_ids, *fast, c.bar_id, c.eos_id])
    short = agent.parse([*c.prefix_ids, *fast[:-3], c.bar_id, c.eos_id])
    assert not whole.failed and not whole.repaired
    assert not short.failed and short.repaired and short.actions.any()
    # Not an action chunk at all: still a decode failure, relaxed or not.
    assert agent.parse([*c.prefix_ids, c.eos_id, c.bar_id, c.eos_id]).failed


# -- a tiny build of the profile, end to end ------------------------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    pytest.importorskip("metaworld", reason=NO_SIM)
    from insight_cli.main import main

    root = tmp_path_factory.mktemp("pi0fast")
    for name in ("a", "b"):
        args = ["sim", "build", "--profile", "pi0fast-like", "--small", "--seed", "5", "--quiet",
                "--in-distribution", "2", "--shift", "2", "--ood", "2", "--out", str(root / name)]
        assert main(args) == 0
    return root / "a", root / "b"


@pytest.mark.slow
@pytest.mark.heavy  # two simulator builds with policy training: about 2 minutes
def test_the_tiny_build_records_its_profile_and_carries_tens_of_tokens(tiny: tuple[Path, Path]) -> None:
    from insight_core.research.datasets import read_dataset
    from insight_sim.tasks import SETTINGS

    record = json.loads((tiny[0] / "build.json").read_text())
    assert record["profile"] == record["config"]["profile"] == "pi0fast-like"
    assert record["config"]["seed"] == 5
    assert (record["config"]["horizon"], record["config"]["execute_steps"]) == (30, 10)
    # The policy learns to emit the demonstrations' chunks: tens of FAST tokens per step.
    assert 30 <= record["policy_training"]["mean_fast_tokens"] <= PI0FAST_LIKE.max_fast_tokens
    for setting in SETTINGS:
        figures = record["figures"][setting]
        assert 0 <= figures["decode_failed_share"] <= 1
        summary = record["settings"][setting]
        assert 0 <= summary["repaired_steps"] <= summary["steps"] - summary["decode_failed_steps"]
        assert set(figures["signal"]["features"]) == set(DEFAULT_CONTRACT.feature_names)
        ds = read_dataset(tiny[0] / "datasets" / setting)
        steps = [s for ep in ds.episodes for s in ep.steps]
        assert figures["fast_tokens_per_step"]["steps"] == len(steps) == record["settings"][setting]["steps"]
        assert all(0 <= s.features.shape[0] <= PI0FAST_LIKE.max_fast_tokens for s in steps)
        for ep in ds.episodes:  # 10 of each 30-step chunk execute: one policy step per 10 env steps
            assert 1 <= len(ep.steps) <= -(-record["config"]["budget"] // 10)


@pytest.mark.slow
@pytest.mark.heavy  # two simulator builds with policy training: about 2 minutes
def test_the_tiny_build_is_deterministic_under_its_seed(tiny: tuple[Path, Path]) -> None:
    from insight_core.research.datasets import read_dataset
    from insight_sim.tasks import SETTINGS

    a, b = (json.loads((p / "build.json").read_text()) for p in tiny)
    assert a["settings"] == b["settings"] and a["figures"] == b["figures"]
    assert (tiny[0] / "policy" / "policy.safetensors").read_bytes() == \
        (tiny[1] / "policy" / "policy.safetensors").read_bytes()
    for setting in SETTINGS:
        ea, eb = (read_dataset(p / "datasets" / setting).episodes for p in tiny)
        assert [e.episode_id for e in ea] == [e.episode_id for e in eb]
        for x, y in zip(ea, eb):
            assert len(x.steps) == len(y.steps)
            for sx, sy in zip(x.steps, y.steps):
                assert sx.label == sy.label and sx.decode_failed == sy.decode_failed
                np.testing.assert_array_equal(sx.top_k_logits, sy.top_k_logits)
