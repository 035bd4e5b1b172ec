"""`build`: the whole benchmark in one folder (demonstrations -> FAST -> policy -> three settings).

Layout of `OUT/`:
- `policy/`: the FAST tokenizer and the behaviour-cloned policy (`insight_sim.bc`).
- `datasets/<setting>/`: one rollout dataset per setting (`insight_core.datasets` format).
- `parts/`: the shards collection resumes from (safe to delete once the build is done).
- `build.json`: sizes, seeds, package versions, wall times, and per setting the policy's success
  rate and the label balance.
Every stage is skipped when its output exists, so re-running the command resumes a build.
"""

from __future__ import annotations

import json
import logging
import platform
import time
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path

from insight_core.config_io import to_dict
from insight_core.errors import InsightError
from insight_sim.bc import POLICY_JSON, BCConfig
from insight_sim.collect import CollectConfig, collect
from insight_sim.tasks import OOD_TASKS, SETTINGS, TRAIN_TASKS

log = logging.getLogger(__name__)
BUILD_JSON = "build.json"
_PACKAGES = ("insight-sidecar", "metaworld", "mujoco", "gymnasium", "tokenizers", "torch", "numpy", "scipy")


@dataclass(frozen=True)
class BuildConfig:
    """Sizes and seeds of one benchmark build."""

    # Expert demonstrations per training task.
    demos_per_task: int = 40
    # A demonstration sample every `demo_stride` steps.
    demo_stride: int = 2
    # Behaviour-cloning optimiser steps.
    bc_steps: int = 2000
    # Policy transformer: width, layers, feed-forward width, most FAST tokens per step.
    d_model: int = 128
    n_layers: int = 3
    d_ff: int = 512
    max_fast_tokens: int = 48
    # Episodes per setting (the paper's sizes: 160 / 469 / 500).
    in_distribution: int = 160
    shift: int = 469
    ood: int = 500
    # Step budget per episode (environment steps).
    budget: int = 150
    # Master seed (demonstrations, training, every setting's start states).
    seed: int = 0
    # Worker processes for the rollouts.
    workers: int = 2
    # Episodes per resumable shard.
    shard_size: int = 8

    def __post_init__(self) -> None:
        for name in ("demos_per_task", "demo_stride", "bc_steps", "d_model", "n_layers", "d_ff",
                     "max_fast_tokens", "in_distribution", "shift", "ood",
                     "budget", "workers", "shard_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InsightError(name, "an integer >= 1", value)


# A tiny build for tests and CI (about a minute on 2 idle cores): a narrow policy, short episodes.
SMALL = BuildConfig(demos_per_task=3, bc_steps=60, d_model=64, n_layers=2, d_ff=256, max_fast_tokens=16,
                    in_distribution=4, shift=4, ood=4, budget=60, shard_size=2)


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def build_policy(cfg: BuildConfig, folder: Path) -> dict:
    """Demonstrations -> FAST tokenizer -> behaviour cloning; saved to `folder`."""
    import torch

    from insight_sim.bc import save_policy, train_policy
    from insight_sim.demos import collect_demonstrations
    from insight_sim.fast import FastConfig, FastTokenizer
    from insight_sim.policy_model import PolicyConfig

    torch.set_num_threads(1)  # faster than 2 threads on a busy 2-core machine
    fast = FastConfig()
    demos = collect_demonstrations(cfg.demos_per_task, fast.horizon, cfg.demo_stride, cfg.budget, cfg.seed)
    tok = FastTokenizer.train(demos.chunks, fast)
    shape = PolicyConfig(fast_vocab=tok.vocab_size, obs_dim=demos.obs.shape[1], d_model=cfg.d_model,
                         n_layers=cfg.n_layers, d_ff=cfg.d_ff, max_fast_tokens=cfg.max_fast_tokens)
    model, record = train_policy(demos, tok, BCConfig(steps=cfg.bc_steps, seed=cfg.seed), shape)
    save_policy(folder, model, tok, record)
    return record


def build(cfg: BuildConfig, out: str | Path, progress: bool = True) -> dict:
    """Build (or resume) the benchmark in `out`; returns what `build.json` records."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    policy = out / "policy"
    t0 = time.perf_counter()
    if not (policy / POLICY_JSON).exists():
        build_policy(cfg, policy)
    times["policy_seconds"] = round(time.perf_counter() - t0, 1)
    training = json.loads((policy / POLICY_JSON).read_text())["training"]
    settings = {}
    common = {"seed": str(cfg.seed), "train_tasks": ",".join(TRAIN_TASKS),
              "ood_tasks": ",".join(f"{k}->{v}" for k, v in OOD_TASKS.items())}
    for setting in SETTINGS:
        t1 = time.perf_counter()
        ccfg = CollectConfig(policy=str(policy), setting=setting, episodes=getattr(cfg, setting),
                             seed=cfg.seed, workers=cfg.workers, shard_size=cfg.shard_size, budget=cfg.budget)
        settings[setting] = collect(ccfg, out, out / "datasets" / setting, common, progress=progress)
        times[f"{setting}_seconds"] = round(time.perf_counter() - t1, 1)
    times["total_seconds"] = round(time.perf_counter() - t0, 1)
    result = {
        "config": to_dict(cfg),
        "train_tasks": list(TRAIN_TASKS),
        "ood_tasks": OOD_TASKS,
        "policy_training": training,
        "settings": settings,
        "wall_times": times,
        "note": "wall times include stages skipped on resume as ~0 s",
        "versions": _versions(),
    }
    (out / BUILD_JSON).write_text(json.dumps(result, indent=2) + "\n")
    return result
