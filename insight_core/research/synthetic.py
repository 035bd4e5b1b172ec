"""Synthetic rollout datasets: FIXTURES for tests, benchmarks and demos, not real robot data.

Failed episodes (outcome 1) turn bad at a random onset step: from there on their steps are
labelled help and their tokens are more uncertain (higher AU/entropy, lower EU/logp, by
`separation` noise standard deviations); successful episodes are all no-help. Every value obeys
the feature ranges (`AU >= 0`, `0 < EU <= 1`, `entropy >= 0`, `logp <= 0`).
"""

from __future__ import annotations

import numpy as np

from insight_core.contract import DEFAULT_CONTRACT, FeatureContract
from insight_core.features import features_from_stats, token_stats
from insight_core.research.records import EpisodeRecord, RolloutDataset, StepRecord


def synthetic_features(rng: np.random.Generator, n_tokens: int, badness: float) -> np.ndarray:
    """(T, 4) float32 features; `badness` in [0, 1+] shifts them towards uncertainty."""
    z = rng.normal(size=(n_tokens, 4))  # (T, 4)
    entropy = np.exp(-0.5 + 0.6 * badness + 0.5 * z[:, 2])
    au = np.exp(-1.0 + 0.6 * badness + 0.5 * z[:, 0])
    eu = 1.0 / (1.0 + np.exp(1.5 - 0.6 * badness - 0.5 * z[:, 1]))
    logp = -np.exp(-2.0 + 0.6 * badness + 0.5 * z[:, 3])
    return np.stack([au, eu, entropy, logp], axis=1).astype(np.float32)


def synthetic_episode(
    rng: np.random.Generator,
    episode_id: str,
    failed: bool,
    *,
    n_steps: int,
    tokens: tuple[int, int] = (8, 40),
    separation: float = 1.0,
    split: str = "in_distribution",
    task: str = "reach",
) -> EpisodeRecord:
    onset = int(rng.integers(n_steps // 3, n_steps)) if failed else n_steps
    steps = []
    for i in range(n_steps):
        bad = i >= onset
        t = int(rng.integers(tokens[0], tokens[1] + 1))
        steps.append(
            StepRecord(index=i, features=synthetic_features(rng, t, separation * bad), label=int(bad))
        )
    return EpisodeRecord(episode_id, "robot-0", task, split, int(failed), "synthetic", tuple(steps))


def synthetic_dataset(
    n_episodes: int = 40,
    *,
    seed: int = 0,
    failure_rate: float = 0.5,
    steps: tuple[int, int] = (10, 30),
    tokens: tuple[int, int] = (8, 40),
    separation: float = 1.0,
    split: str = "in_distribution",
    contract: FeatureContract = DEFAULT_CONTRACT,
    prefix: str = "ep",
) -> RolloutDataset:
    """A labelled FIXTURE dataset; deterministic under `seed`."""
    rng = np.random.default_rng(seed)
    tasks = ("reach", "push", "pick-place", "drawer-open")
    episodes = []
    for e in range(n_episodes):
        failed = bool(rng.random() < failure_rate) if e >= 2 else bool(e)  # both outcomes present
        episodes.append(
            synthetic_episode(
                rng,
                f"{prefix}-{e:04d}",
                failed,
                n_steps=int(rng.integers(steps[0], steps[1] + 1)),
                tokens=tokens,
                separation=separation,
                split=split,
                task=tasks[e % len(tasks)],
            )
        )
    meta = {"source": "insight_core.research.synthetic (fixture)", "seed": str(seed)}
    return RolloutDataset(contract, tuple(episodes), meta)


def synthetic_replay_dataset(
    n_episodes: int = 12,
    *,
    seed: int = 0,
    steps: tuple[int, int] = (4, 8),
    action_tokens: tuple[int, int] = (5, 35),
    vocab: int = 512,
    contract: FeatureContract = DEFAULT_CONTRACT,
) -> RolloutDataset:
    """A FIXTURE dataset whose steps carry replayable top-K payloads, as recorded rollouts do.

    Each step decodes `head_trim + n + tail_trim` tokens (pi0-FAST's shape) from random
    full-vocabulary logits whose spread grows along the episode; the stored features are the
    core's features of those logits, so wire replays (form 2) and stored features agree. Odd
    episodes fail; episode 3 has one decode failure. Labels mark the second half of failures.
    """
    rng = np.random.default_rng(seed)
    episodes = []
    for e in range(n_episodes):
        n_steps = int(rng.integers(steps[0], steps[1] + 1))
        failed = e % 2 == 1
        records = []
        for i in range(n_steps):
            n_tokens = contract.head_trim + int(rng.integers(*action_tokens)) + contract.tail_trim
            logits = rng.normal(0, 2 + 0.2 * i, (n_tokens, vocab)).astype(np.float32)  # (T_raw, V)
            stats = token_stats(logits, top_k=contract.top_k)
            records.append(StepRecord(
                index=i,
                features=features_from_stats(stats, contract).values,
                label=int(failed and i >= n_steps // 2),
                decode_failed=e == 3 and i == 1,
                top_k_logits=stats.top_k.astype(np.float32),
                log_normalizer=stats.log_normalizer.astype(np.float32),
                entropy=stats.entropy.astype(np.float32),
                chosen_logit=stats.chosen_logit.astype(np.float32),
            ))
        episodes.append(EpisodeRecord(f"replay-{e:04d}", "robot-0", "reach", "in_distribution",
                                      int(failed), "synthetic", tuple(records)))
    meta = {"source": "insight_core.research.synthetic.synthetic_replay_dataset (fixture)", "seed": str(seed)}
    return RolloutDataset(contract, tuple(episodes), meta)
