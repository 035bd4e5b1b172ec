"""`build`: the whole benchmark in one folder (demonstrations -> FAST -> policy -> three settings).

Layout of `OUT/`:
- `policy/`: the FAST tokenizer and the behaviour-cloned policy (`insight_sim.bc`).
- `policy_ood/` (profiles with `ood_policy_tasks`, e.g. `mixed`): a second policy, trained with
  seed + 1 on its own demonstrations of other tasks, that rolls out the `ood` setting (the
  paper's Sim-OOD: a different policy on other tasks).
- `datasets/<setting>/`: one rollout dataset per setting (`insight_core.research.datasets` format).
- `parts/`: the shards collection resumes from (safe to delete once the build is done).
- `build.json`: the profile, sizes, seeds, package versions, wall times, per setting the policy's
  success rate and the label balance, and (`figures`) the FAST tokens per step, the decode-failure
  share and the single-feature signal.
Every stage is skipped when its output exists, so re-running the command resumes a build; a
policy's behaviour cloning saves its state every 100 steps (`policy*/bc_resume.pt`, removed when
done) and goes on from it, to the same policy bit for bit. With `--workers` 2 or more the two
policies of a `mixed` build train at once, one process each.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing as mp
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path

from insight_core.config_io import to_dict
from insight_core.errors import InsightError
from insight_core.research.datasets import read_dataset
from insight_sim.bc import POLICY_JSON, BCConfig
from insight_sim.collect import CollectConfig, collect
from insight_sim.signal import setting_figures
from insight_sim.tasks import OOD_TASKS, SETTINGS, TRAIN_TASKS, check_tasks

log = logging.getLogger(__name__)
BC_RESUME = "bc_resume.pt"  # a policy folder's training state while it trains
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
    # The policy's training tasks (in_distribution and shift run them); () for TRAIN_TASKS.
    tasks: tuple[str, ...] = ()
    # Non-empty: the `ood` setting is rolled out on these tasks (their own instructions) by a
    # second policy trained on their demonstrations with seed + 1 (`policy_ood/`); () for the
    # held-out tasks of OOD_TASKS run by the one policy with the nearest training task's instruction.
    ood_policy_tasks: tuple[str, ...] = ()
    # How far the shift setting goes (`insight_sim.tasks.episode_spec`): 1 draws from half the
    # reset range again on each side and starts the arm up to 5 cm off; 0.5 half of both.
    shift_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0 < self.shift_scale <= 1:
            raise InsightError("shift_scale", "a number in (0, 1]", self.shift_scale)
        if self.profile not in PROFILE_NAMES:
            raise InsightError("profile", f"one of {list(PROFILE_NAMES)}", self.profile)
        object.__setattr__(self, "tasks", check_tasks(self.tasks, "tasks"))
        object.__setattr__(self, "ood_policy_tasks", check_tasks(self.ood_policy_tasks, "ood_policy_tasks"))
        if set(self.ood_policy_tasks) & set(self.tasks or TRAIN_TASKS):
            raise InsightError("ood_policy_tasks", "tasks the first policy does not train on",
                               sorted(set(self.ood_policy_tasks) & set(self.tasks or TRAIN_TASKS)))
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


PROFILE_NAMES = ("default", "pi0fast-like", "mixed")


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
# mixed (issue 30): a benchmark where every in-distribution task both succeeds and fails, so that
# telling success from failure is not telling the task. The default build's (10, 4) chunks, all
# executed (its policy succeeds at 57-100 % per task), with pi0-FAST-like token counts from finer
# quantisation (scale 40, FAST's characters over a 257-value range) and a small BPE vocabulary
# (258: 2 merges over the 256 bytes, so tens of tokens per step; the first full build's 264 gave
# its policy's steps a median of 19 tokens, below the target's 23; a probe at 258 with 3,000 BC
# steps gave 33-36 and every in-distribution task 37-70 %, docs/research.md); relaxed decoding,
# cached decoding, bucketed BC as pi0fast-like; 3,000 BC steps. The training tasks replace
# drawer-open (100 % in the default build, the only task pi0fast-like solved) by sweep-into.
# The ood set is a different policy (seed + 1, its own demonstrations) on four other tasks with
# their own instructions. The shift goes 0.6 as far as the other profiles' (`shift_scale`):
# at 1.0 pick-place fell to 8.5 % under shift, below the target's 10 %.
MIXED = BuildConfig(profile="mixed", horizon=10, fast_scale=40.0, fast_min_token=-128, fast_max_token=128,
                    fast_alphabet="unicode", fast_vocab=258, max_fast_tokens=96, fast_relaxed_decoding=True,
                    cached_decoding=True, bucketed_bc=True, bc_steps=3000, shift_scale=0.6,
                    tasks=("push-v3", "pick-place-v3", "door-open-v3", "sweep-into-v3"),
                    ood_policy_tasks=tuple(OOD_TASKS))
PROFILES = {"default": BuildConfig(), "pi0fast-like": PI0FAST_LIKE, "mixed": MIXED}
# The tiny build of each profile (tests): the default's is SMALL; the others keep their tokenizer.
SMALL_PROFILES = {
    "default": SMALL,
    "pi0fast-like": dataclasses.replace(PI0FAST_LIKE, demos_per_task=3, bc_steps=60, d_model=64, n_layers=2,
                                        d_ff=256, in_distribution=4, shift=4, ood=4, budget=60, shard_size=2),
    "mixed": dataclasses.replace(MIXED, demos_per_task=3, bc_steps=60, d_model=64, n_layers=2, d_ff=256,
                                 in_distribution=4, shift=4, ood=4, budget=60, shard_size=2),
}
# What the mixed profile is built to be (checked on its build, recorded as `targets` in build.json).
MIXED_TARGETS = {"in_distribution_task_success": (0.3, 0.8), "shift_success_above": 0.1,
                 "fast_tokens_median": (23, 60)}


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def build_policy(cfg: BuildConfig, folder: Path, tasks: tuple[str, ...] = (),
                 seed: int | None = None) -> dict:
    """Demonstrations of `tasks` (default: the config's) -> FAST tokenizer -> behaviour cloning,
    under `seed` (default: the config's); saved to `folder`."""
    import torch

    from insight_sim.bc import save_policy, train_policy
    from insight_sim.demos import collect_demonstrations
    from insight_sim.fast import FastTokenizer
    from insight_sim.policy_model import PolicyConfig

    torch.set_num_threads(1)  # faster than 2 threads on a busy 2-core machine
    fast = cfg.fast_config()
    seed = cfg.seed if seed is None else seed
    demos = collect_demonstrations(cfg.demos_per_task, fast.horizon, cfg.demo_stride, cfg.budget, seed,
                                   tasks or cfg.tasks)
    tok = FastTokenizer.train(demos.chunks, fast)
    shape = PolicyConfig(fast_vocab=tok.vocab_size, obs_dim=demos.obs.shape[1], d_model=cfg.d_model,
                         n_layers=cfg.n_layers, d_ff=cfg.d_ff, max_fast_tokens=cfg.max_fast_tokens,
                         execute_steps=cfg.execute_steps, cached_decoding=cfg.cached_decoding)
    bc = BCConfig(steps=cfg.bc_steps, seed=seed, bucketed=cfg.bucketed_bc)
    model, record = train_policy(demos, tok, bc, shape, resume=folder / BC_RESUME)
    save_policy(folder, model, tok, record)
    return record


def mixed_targets(settings: dict, figures: dict) -> dict:
    """Whether a build meets `MIXED_TARGETS`: every in-distribution task's success rate in range,
    every shifted task's above the floor and below its in-distribution rate, the median FAST
    tokens per decoded step in range in every setting."""
    lo, hi = MIXED_TARGETS["in_distribution_task_success"]
    floor = MIXED_TARGETS["shift_success_above"]
    ind = settings["in_distribution"]["success_rate_by_task"]
    shift = settings["shift"]["success_rate_by_task"]
    tlo, thi = MIXED_TARGETS["fast_tokens_median"]
    tokens = {s: _decoded_median(f) for s, f in figures.items()}
    checks = {
        "in_distribution_task_success": all(lo <= v <= hi for v in ind.values()),
        "shift_task_success": all(floor < v < ind.get(t, 1.0) for t, v in shift.items()),
        "fast_tokens_median": all(v is not None and tlo <= v <= thi for v in tokens.values()),
    }
    return {"wanted": MIXED_TARGETS, "met": checks, "all_met": all(checks.values()),
            "decoded_fast_tokens_median": tokens}


def _decoded_median(fig: dict) -> float | None:
    v = fig.get("fast_tokens_per_decoded_step") or {}
    return v.get("median")


def build(cfg: BuildConfig, out: str | Path, progress: bool = True) -> dict:
    """Build (or resume) the benchmark in `out`; returns what `build.json` records."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    policy = out / "policy"
    t0 = time.perf_counter()
    ood_policy = out / "policy_ood" if cfg.ood_policy_tasks else policy
    jobs = [(policy, (), None)] + ([(ood_policy, cfg.ood_policy_tasks, cfg.seed + 1)]
                                   if cfg.ood_policy_tasks else [])
    todo = [job for job in jobs if not (job[0] / POLICY_JSON).exists()]
    if len(todo) > 1 and cfg.workers > 1:  # independent trainings (own tasks, own seed): at once
        with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
            for done in [pool.submit(build_policy, cfg, *job) for job in todo]:
                done.result()
    else:
        for job in todo:
            build_policy(cfg, *job)
    times["policy_seconds"] = round(time.perf_counter() - t0, 1)  # both policies, where two
    training = json.loads((policy / POLICY_JSON).read_text())["training"]
    ood_training = (json.loads((ood_policy / POLICY_JSON).read_text())["training"]
                    if cfg.ood_policy_tasks else None)
    settings = {}
    train_tasks = cfg.tasks or TRAIN_TASKS
    if cfg.ood_policy_tasks:
        ood_desc = ",".join(cfg.ood_policy_tasks) + f" (policy_ood, seed {cfg.seed + 1}, own instructions)"
    else:
        ood_desc = ",".join(f"{k}->{v}" for k, v in OOD_TASKS.items())
    common = {"seed": str(cfg.seed), "train_tasks": ",".join(train_tasks), "ood_tasks": ood_desc}
    for setting in SETTINGS:
        t1 = time.perf_counter()
        other = setting == "ood" and bool(cfg.ood_policy_tasks)
        ccfg = CollectConfig(policy=str(ood_policy if other else policy), setting=setting,
                             episodes=getattr(cfg, setting), seed=cfg.seed, workers=cfg.workers,
                             shard_size=cfg.shard_size, budget=cfg.budget,
                             tasks=cfg.ood_policy_tasks if other else cfg.tasks, shift_scale=cfg.shift_scale)
        settings[setting] = collect(ccfg, out, out / "datasets" / setting, common, progress=progress)
        times[f"{setting}_seconds"] = round(time.perf_counter() - t1, 1)
    times["total_seconds"] = round(time.perf_counter() - t0, 1)
    figures = {setting: setting_figures(read_dataset(out / "datasets" / setting)) for setting in SETTINGS}
    result = {
        "profile": cfg.profile,
        "config": to_dict(cfg),
        "train_tasks": list(train_tasks),
        "ood_tasks": list(cfg.ood_policy_tasks) if cfg.ood_policy_tasks else OOD_TASKS,
        "policy_training": training,
        **({"ood_policy_training": ood_training} if ood_training is not None else {}),
        "settings": settings,
        "figures": figures,
        "wall_times": times,
        "note": "wall times include stages skipped on resume as ~0 s",
        "versions": _versions(),
    }
    if cfg.profile == "mixed":
        result["targets"] = mixed_targets(settings, figures)
    (out / BUILD_JSON).write_text(json.dumps(result, indent=2) + "\n")
    return result
