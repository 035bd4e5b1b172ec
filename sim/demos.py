"""Demonstrations: Meta-World's scripted experts on the training tasks, cut into action chunks.

Each expert episode starts from an in-distribution draw and runs closed-loop until success plus
one chunk (or the step budget). Every `stride`-th step becomes a training sample: the observation
there and the next `horizon` expert actions (the chunk the policy must predict).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass

import numpy as np

from insight_sim.tasks import TRAIN_TASKS, EnvCache, episode_spec, expert_policy, reset

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Demonstrations:
    """Behaviour-cloning samples."""

    obs: np.ndarray  # (N, 39) float32 observation at the chunk's first step
    task: np.ndarray  # (N,) int64 index into the policy's tasks (TRAIN_TASKS by default)
    chunks: np.ndarray  # (N, H, 4) float32 expert actions, clipped to [-1, 1]
    episode: np.ndarray  # (N,) int64 demonstration episode each sample came from
    expert_success: float  # share of expert episodes that succeeded within the budget

    def __post_init__(self) -> None:
        n = self.obs.shape[0]
        for name in ("task", "chunks", "episode"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"{name}: expected {n} rows, got {getattr(self, name).shape[0]}")


def collect_demonstrations(
    episodes_per_task: int, horizon: int, stride: int, budget: int, seed: int, tasks: tuple[str, ...] = ()
) -> Demonstrations:
    """Run the experts on `tasks` (default: TRAIN_TASKS); deterministic under `seed`."""
    with warnings.catch_warnings():
        # The experts' gains exceed 1 on purpose; Meta-World warns about it on every action.
        warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
        return _collect(episodes_per_task, horizon, stride, budget, seed, tuple(tasks))


def _collect(episodes_per_task: int, horizon: int, stride: int, budget: int, seed: int,
             task_list: tuple[str, ...]) -> Demonstrations:
    envs = EnvCache()
    rng = np.random.default_rng([seed, 0xDE70])
    obs_rows, tasks, chunks, eps = [], [], [], []
    successes = 0
    n_total = episodes_per_task * len(task_list or TRAIN_TASKS)
    for index in range(n_total):
        spec = episode_spec("in_distribution", index, rng, envs, task_list)
        env, expert = envs(spec.env_name), expert_policy(spec.env_name)
        obs = reset(env, spec)
        trace_obs, trace_act = [], []
        stop = budget
        for t in range(budget + horizon):
            action = np.clip(expert.get_action(obs), -1.0, 1.0).astype(np.float32)
            trace_obs.append(obs.astype(np.float32))
            trace_act.append(action)
            obs, _, _, _, info = env.step(action)
            if info["success"] and stop == budget:
                stop = t + 1
                successes += 1
            if t + 1 >= min(stop + horizon, env.max_path_length):
                break
        acts = np.stack(trace_act)  # (L, 4)
        for start in range(0, min(stop, len(acts) - horizon + 1), stride):
            obs_rows.append(trace_obs[start])
            tasks.append(spec.task_id)
            chunks.append(acts[start : start + horizon])
            eps.append(index)
    log.info("demonstrations: %d episodes, %d samples, expert success %.2f",
             n_total, len(obs_rows), successes / n_total)
    return Demonstrations(
        np.stack(obs_rows), np.asarray(tasks, dtype=np.int64), np.stack(chunks),
        np.asarray(eps, dtype=np.int64), successes / n_total,
    )
