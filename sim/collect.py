"""`collect`: roll a trained policy out in one setting, in parallel, resumably, deterministically.

Episodes are grouped into shards of `shard_size`. Each shard is written (through
`insight_core.research.datasets`) to `WORK/parts/<setting>/shard-NNNNN/` with a `summary.json` beside it;
a shard whose summary exists is done, so an interrupted run resumes where it stopped. When every
shard is done they are merged into one dataset folder. Episode `i` of a setting draws its start
from `numpy.random.default_rng([seed, setting, i])`, so the result does not depend on the number
of workers or on the order in which shards finish.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insight_core.contract import DEFAULT_CONTRACT, FeatureContract
from insight_core.errors import InsightError
from insight_core.research.datasets import DatasetWriter, read_dataset, write_dataset
from insight_core.research.records import RolloutDataset
from insight_sim.rollout import RolloutConfig
from insight_sim.tasks import SETTINGS, check_tasks

log = logging.getLogger(__name__)
SUMMARY = "summary.json"


@dataclass(frozen=True)
class CollectConfig:
    """One setting's rollouts."""

    # Policy folder (from `insight sim build` or `train_policy` + `save_policy`).
    policy: str
    # "in_distribution", "shift" or "ood".
    setting: str
    # Number of episodes.
    episodes: int
    # Seed of the episodes' start states.
    seed: int = 0
    # Worker processes.
    workers: int = 2
    # Episodes per shard (the unit of parallel work and of resuming).
    shard_size: int = 8
    # Step budget per episode.
    budget: int = 150
    # The policy's own training tasks, each run with its own instruction (`insight_sim.tasks.
    # episode_spec`); () for the setting's default tasks and instructions.
    tasks: tuple[str, ...] = ()
    # How far the shift setting goes (`insight_sim.tasks.episode_spec`; 1: the default).
    shift_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.setting not in SETTINGS:
            raise InsightError("setting", f"one of {list(SETTINGS)}", self.setting)
        object.__setattr__(self, "tasks", check_tasks(self.tasks))
        for name in ("episodes", "workers", "shard_size", "budget"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InsightError(name, "an integer >= 1", value)


# -- worker side -------------------------------------------------------------------------------
_WORKER: dict = {}  # per worker process: the loaded agent and environments (never shared)


def _init_worker(policy: str) -> None:
    import torch

    from insight_sim.agent import Agent
    from insight_sim.bc import load_policy
    from insight_sim.tasks import EnvCache

    torch.set_num_threads(1)
    model, tok, _ = load_policy(policy)
    _WORKER.update(agent=Agent(model, tok), envs=EnvCache(), policy_id=Path(policy).resolve().name)


def _run_shard(job: tuple[CollectConfig, int, str, FeatureContract]) -> dict:
    from insight_sim.rollout import run_episode
    from insight_sim.tasks import SETTINGS, episode_spec

    cfg, shard, folder, contract = job
    agent, envs = _WORKER["agent"], _WORKER["envs"]
    first = shard * cfg.shard_size
    episodes, summaries = [], []
    for i in range(first, min(first + cfg.shard_size, cfg.episodes)):
        rng = np.random.default_rng([cfg.seed, SETTINGS.index(cfg.setting), i])
        spec = episode_spec(cfg.setting, i, rng, envs, cfg.tasks, cfg.shift_scale)
        record, summary = run_episode(agent, envs(spec.env_name), spec, f"{cfg.setting}-{i:05d}",
                                      cfg.setting, _WORKER["policy_id"], RolloutConfig(cfg.budget), contract)
        episodes.append(record)
        summaries.append({"episode": i, "task": spec.env_name, **summary})
    write_dataset(folder, RolloutDataset(contract, tuple(episodes), {}), overwrite=True)
    (Path(folder) / SUMMARY).write_text(json.dumps(summaries) + "\n")
    return {"shard": shard, "episodes": len(episodes)}


# -- driver side -------------------------------------------------------------------------------
def collect(cfg: CollectConfig, work: str | Path, out: str | Path, metadata: dict[str, str] | None = None,
            contract: FeatureContract = DEFAULT_CONTRACT, progress: bool = True) -> dict:
    """Run (or resume) the setting's shards under `work`, merge them into the dataset `out`.

    Returns the setting's summary: success rate per task and overall, label balance, decodes.
    """
    from tqdm import tqdm

    from insight_sim.bc import check_policy

    check_policy(cfg.policy)
    parts = Path(work) / "parts" / cfg.setting
    n_shards = -(-cfg.episodes // cfg.shard_size)
    todo = [s for s in range(n_shards) if not (parts / f"shard-{s:05d}" / SUMMARY).exists()]
    jobs = [(cfg, s, str(parts / f"shard-{s:05d}"), contract) for s in todo]
    remaining = sum(min(cfg.shard_size, cfg.episodes - s * cfg.shard_size) for s in todo)
    bar = tqdm(total=cfg.episodes, initial=cfg.episodes - remaining, desc=f"collect {cfg.setting}",
               unit="ep", disable=not progress)
    if jobs:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(cfg.workers, len(jobs)), initializer=_init_worker, initargs=(cfg.policy,)) as pool:
            for done in pool.imap_unordered(_run_shard, jobs):
                bar.update(done["episodes"])
    bar.close()
    summaries = []
    meta = {"setting": cfg.setting, "seed": str(cfg.seed), "budget": str(cfg.budget),
            "policy": str(cfg.policy), **(metadata or {})}
    with DatasetWriter(out, contract, meta, overwrite=True) as writer:
        for s in range(n_shards):
            folder = parts / f"shard-{s:05d}"
            for ep in read_dataset(folder).episodes:
                writer.write(ep)
            summaries.extend(json.loads((folder / SUMMARY).read_text()))
    return summarize_setting(cfg.setting, summaries)


def summarize_setting(setting: str, summaries: list[dict]) -> dict:
    """Success rates per task and overall, and the label balance, from the episodes' summaries."""
    by_task: dict[str, list[bool]] = {}
    for s in summaries:
        by_task.setdefault(s["task"], []).append(bool(s["success"]))
    steps = sum(s["steps"] for s in summaries)
    n = len(summaries)
    successes = sum(s["success"] for s in summaries)
    return {
        "setting": setting,
        "episodes": n,
        "success_rate": successes / n if n else float("nan"),
        "success_rate_by_task": {t: float(np.mean(v)) for t, v in sorted(by_task.items())},
        "failed_episodes": n - successes,
        "steps": steps,
        "help_steps": sum(s["help_steps"] for s in summaries),
        "help_share": sum(s["help_steps"] for s in summaries) / steps if steps else float("nan"),
        "decode_failed_steps": sum(s["decode_failures"] for s in summaries),
        "episodes_with_decode_failure": sum(s["decode_failures"] > 0 for s in summaries),
        # Shards written before relaxed decoding existed were strict: none repaired.
        "repaired_steps": sum(s.get("repaired_steps", 0) for s in summaries),
    }
