"""One episode of the policy in Meta-World, recorded as a pi0-FAST server's token data would be.

Each policy step generates tokens from the observation, decodes the chunk and executes all of it
(zeros after a decode failure) unless the task is solved part-way. The step stores the features
under the contract (from the full-vocabulary logits, via `insight_core.features`), the top-K
logits of every generated token with the full log-normaliser, entropy and chosen logit (a wire
payload), the strong label and the decode flag.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from insight_core.contract import FeatureContract
from insight_core.features import features_from_stats, token_stats
from insight_core.research.records import EpisodeRecord, StepRecord
from insight_sim.agent import Agent
from insight_sim.labels import ProgressAnnotator, potential, run_chunk
from insight_sim.tasks import EpisodeSpec, reset


@dataclass(frozen=True)
class RolloutConfig:
    """How long an episode may run."""

    # Environment steps before the episode counts as failed (15 chunks of 10).
    budget: int = 150

    def __post_init__(self) -> None:
        if not isinstance(self.budget, int) or self.budget < 1:
            raise ValueError(f"budget: expected an integer >= 1, got {self.budget!r}")


def record_step(index: int, ids: list[int], logits: np.ndarray, label: int, decode_failed: bool,
                contract: FeatureContract) -> StepRecord:
    """A step record from one step's generated ids and full-vocabulary logits `(T, V)`."""
    stats = token_stats(logits, np.asarray(ids, dtype=np.int64), top_k=contract.top_k)
    feats = features_from_stats(stats, contract).values  # (T - trims, 4)
    f32 = np.float32
    return StepRecord(
        index=index, features=feats, label=label, decode_failed=decode_failed,
        top_k_logits=stats.top_k.astype(f32), log_normalizer=stats.log_normalizer.astype(f32),
        entropy=stats.entropy.astype(f32), chosen_logit=stats.chosen_logit.astype(f32),
    )


def run_episode(agent: Agent, env, spec: EpisodeSpec, episode_id: str, split: str, policy_id: str,
                config: RolloutConfig, contract: FeatureContract) -> tuple[EpisodeRecord, dict]:
    """Roll out one episode; returns the record and a summary (steps, success, decode failures)."""
    obs = reset(env, spec)
    annotator = ProgressAnnotator(potential(env))
    steps: list[StepRecord] = []
    t, success, failures, repaired = 0, False, 0, 0
    while t < config.budget and not success:
        out = agent.act(obs, spec.task_id)
        obs, t, potentials, success = run_chunk(env, obs, out.chunk, t, config.budget)
        label = annotator.label(potentials, success)
        failures += out.decode_failed
        repaired += out.repaired
        steps.append(record_step(len(steps), out.ids, out.logits, label, out.decode_failed, contract))
    record = EpisodeRecord(
        episode_id=episode_id, robot_id="sim-0", task=spec.env_name, split=split,
        outcome=0 if success else 1, policy_id=policy_id, steps=tuple(steps),
    )
    summary = {"env_steps": t, "steps": len(steps), "success": success, "decode_failures": failures,
               "repaired_steps": repaired,
               "help_steps": int(sum(s.label for s in steps)),
               "instruction": spec.instructed}
    return record, summary
