"""`build`: the whole benchmark in one folder (demonstrations -> FAST -> policy -> three settings).

Layout of `OUT/`:
- `policy/`: the FAST tokenizer and the behaviour-cloned policy (`insight_sim.bc`).
- `datasets/<setting>/`: one rollout dataset per setting (`insight_core.research.datasets` format).
- `parts/`: the shards collection resumes from (safe to delete once the build is done).
- `build.json`: the profile, sizes, seeds, package versions, wall times, per setting the policy's
  success rate and the label balance, and (`figures`) the FAST tokens per step, the decode-failure
  share and the single-feature signal.
Every stage is skipped when its output exists, so re-running the command resumes a build.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import platform
import time
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path

from insight_core.config_io import to_dict
from insight_core.errors import InsightError
from insight_core.research.datasets import read_dataset
from insight_sim.bc import POLICY_JSON, BCConfig
from insight_sim.collect import CollectConfig, collect
from insight_sim.signal import setting_figures
from insight_sim.tasks import OOD_TASKS, SETTINGS, TRAIN_TASKS

log = logging.getLogger(__name__)
BUILD_JSON = "build.json"
_PACKAGES = ("insight-sidecar", "metaworld", "mujoco", "gymnasium", "tokenizers", "torch", "numpy", "scipy")


@dataclass(frozen=True)
class BuildConfig:
    """Sizes and seeds of one benchmark build (the defaults are the `default` profile)."""

    # The named preset this configuration starts from (`PROFILES`); recorded in build.json.
    profile: str = "default"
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
    # FAST tokenizer (`insight_sim.fast.FastConfig`): chunk length in environment steps, DCT scale,
    # clipping range of the rounded coefficients, alphabet, BPE vocabulary.
    horizon: int = 10
    fast_scale: float = 10.0
    fast_min_token: int = -64
    fast_max_token: int = 64
    fast_alphabet: str = "byte"
    fast_vocab: int = 1024
    # A wrong number of coefficients: strict (zeros, a decode failure) or relaxed as LeRobot's
    # pi0-FAST (padded or cut, a repaired step) (`insight_sim.fast.FastConfig.relaxed_decoding`).
    fast_relaxed_decoding: bool = False
    # Actions of each chunk executed before the policy is queried again (0: the whole chunk).
    execute_steps: int = 0
    # Key/value-cached greedy decoding in the rollouts (`PolicyConfig.cached_decoding`).
    cached_decoding: bool = False
    # Length-bucketed behaviour-cloning batches (`BCConfig.bucketed`).
    bucketed_bc: bool = False

    def __post_init__(self) -> None:
        if self.profile not in PROFILE_NAMES:
            raise InsightError("profile", f"one of {list(PROFILE_NAMES)}", self.profile)
        for name in ("demos_per_task", "demo_stride", "bc_steps", "d_model", "n_layers", "d_ff",
                     "max_fast_tokens", "in_distribution", "shift", "ood",
                     "budget", "workers", "shard_size", "horizon", "fast_vocab"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InsightError(name, "an integer >= 1", value)
        if self.execute_steps < 0 or self.execute_steps > self.horizon:
            raise InsightError("execute_steps", f"an integer in [0, horizon = {self.horizon}]",
                               self.execute_steps)

    def fast_config(self):
        from insight_sim.fast import FastConfig

        return FastConfig(horizon=self.horizon, scale=self.fast_scale, min_token=self.fast_min_token,
                          max_token=self.fast_max_token, vocab_size=self.fast_vocab,
                          alphabet=self.fast_alphabet, relaxed_decoding=self.fast_relaxed_decoding)


PROFILE_NAMES = ("default", "pi0fast-like")


# A tiny build for tests and CI (about a minute on 2 idle cores): a narrow policy, short episodes.
SMALL = BuildConfig(demos_per_task=3, bc_steps=60, d_model=64, n_layers=2, d_ff=256, max_fast_tokens=16,
                    in_distribution=4, shift=4, ood=4, budget=60, shard_size=2)

# pi0-FAST-like: 30-step chunks (the horizon of the release's pi0-FAST fine-tune) of which the first
# 10 execute before the policy is queried again (openpi's replan), four times finer quantisation
# (scale 40, FAST's characters over a 513-value range), a 1024-token BPE (FAST's default for a
# trained tokenizer), up to 128 FAST tokens per step (pi0-FAST's own budget is 180-256 tokens) and
# LeRobot's relaxed decoding (a wrong number of coefficients is padded or cut, not zeroed).
PI0FAST_LIKE = BuildConfig(profile="pi0fast-like", horizon=30, fast_scale=40.0, fast_min_token=-256,
                           fast_max_token=256, fast_alphabet="unicode", fast_vocab=1024, max_fast_tokens=128,
                           fast_relaxed_decoding=True, execute_steps=10, cached_decoding=True,
                           bucketed_bc=True)
PROFILES = {"default": BuildConfig(), "pi0fast-like": PI0FAST_LIKE}
# The tiny build of each profile (tests): the default's is SMALL; the others keep their tokenizer.
SMALL_PROFILES = {
    "default": SMALL,
    "pi0fast-like": dataclasses.replace(PI0FAST_LIKE, demos_per_task=3, bc_steps=60, d_model=64, n_layers=2,
                                        d_ff=256, in_distribution=4, shift=4, ood=4, budget=60, shard_size=2),
}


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
    from insight_sim.fast import FastTokenizer
    from insight_sim.policy_model import PolicyConfig

    torch.set_num_threads(1)  # faster than 2 threads on a busy 2-core machine
    fast = cfg.fast_config()
    demos = collect_demonstrations(cfg.demos_per_task, fast.horizon, cfg.demo_stride, cfg.budget, cfg.seed)
    tok = FastTokenizer.train(demos.chunks, fast)
    shape = PolicyConfig(fast_vocab=tok.vocab_size, obs_dim=demos.obs.shape[1], d_model=cfg.d_model,
                         n_layers=cfg.n_layers, d_ff=cfg.d_ff, max_fast_tokens=cfg.max_fast_tokens,
                         execute_steps=cfg.execute_steps, cached_decoding=cfg.cached_decoding)
    bc = BCConfig(steps=cfg.bc_steps, seed=cfg.seed, bucketed=cfg.bucketed_bc)
    model, record = train_policy(demos, tok, bc, shape)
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
    figures = {setting: setting_figures(read_dataset(out / "datasets" / setting)) for setting in SETTINGS}
    result = {
        "profile": cfg.profile,
        "config": to_dict(cfg),
        "train_tasks": list(TRAIN_TASKS),
        "ood_tasks": OOD_TASKS,
        "policy_training": training,
        "settings": settings,
        "figures": figures,
        "wall_times": times,
        "note": "wall times include stages skipped on resume as ~0 s",
        "versions": _versions(),
    }
    (out / BUILD_JSON).write_text(json.dumps(result, indent=2) + "\n")
    return result
