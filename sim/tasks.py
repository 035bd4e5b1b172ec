"""Meta-World tasks, their scripted experts, and how each setting draws an episode's initial state.

Settings (mirroring the paper's deployments):
- `in_distribution`: the four training tasks, object/goal positions drawn from the environment's
  own reset ranges (the demonstrations' distribution).
- `shift`: the same tasks, positions drawn from a box half as wide again on each side of the
  reset range and outside the range in at least one coordinate, and the arm starting up to 5 cm
  away from its usual pose (a robot that was not homed exactly).
- `ood`: held-out tasks the policy never saw (a wall in the way, a different object or motion),
  run with the instruction (task id) of the most similar training task.

A build may give its policy other training tasks (`tasks`, from `TASK_POOL`); the `mixed` profile
does, and its `ood` setting is rolled out by a second policy trained on the held-out tasks (its
own instructions: `task_id` indexes that policy's task list), as the paper's Sim-OOD set is a
different policy on other tasks.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from insight_core.errors import InsightError

SETTINGS = ("in_distribution", "shift", "ood")
# The training tasks; the policy's task id is the index in this tuple.
TRAIN_TASKS = ("push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3")
# Held-out task -> the training task whose instruction the policy is given.
OOD_TASKS = {
    "push-wall-v3": "push-v3",
    "pick-place-wall-v3": "pick-place-v3",
    "door-close-v3": "door-open-v3",
    "window-open-v3": "drawer-open-v3",
}
# Every task a build may train a policy on or hold out (each has a scripted expert).
TASK_POOL = (*TRAIN_TASKS, *OOD_TASKS, "sweep-into-v3", "basketball-v3", "hammer-v3", "plate-slide-v3",
             "coffee-push-v3")
# Meta-World re-draws a goal closer than this (xy) to the object, which a frozen draw cannot do.
_MIN_OBJ_GOAL_XY = 0.15
_SHIFT_WIDEN = 0.5  # the shifted box adds this fraction of the range's width on each side
_HAND_OFFSET = 0.05  # metres, per coordinate, for the shifted arm start


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything that fixes one episode's start."""

    # Meta-World environment name, e.g. "push-v3".
    env_name: str
    # The training task the policy is told it is doing (index into TRAIN_TASKS).
    task_id: int
    # The environment's reset vector (object and goal positions).
    rand_vec: tuple[float, ...]
    # Offset added to the arm's start position (metres).
    hand_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # The instruction the policy is given (the task it is told it is doing); "" for the default
    # task list's TRAIN_TASKS[task_id].
    instruction: str = ""

    def __post_init__(self) -> None:
        if self.env_name not in TASK_POOL:
            raise InsightError("env_name", f"one of {list(TASK_POOL)}", self.env_name)
        if not 0 <= self.task_id < len(TRAIN_TASKS):
            raise InsightError("task_id", f"an index in [0, {len(TRAIN_TASKS)})", self.task_id)

    @property
    def instructed(self) -> str:
        """The task the policy was told it is doing."""
        return self.instruction or TRAIN_TASKS[self.task_id]


class EnvCache:
    """One environment per task name, built on first use (per process)."""

    def __init__(self) -> None:
        self._envs: dict[str, object] = {}

    def __call__(self, env_name: str):
        if env_name not in self._envs:
            self._envs[env_name] = make_env(env_name)
        return self._envs[env_name]


def make_env(env_name: str):
    """A goal-observable Meta-World environment (state observations, no rendering)."""
    import metaworld

    key = f"{env_name}-goal-observable"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key](seed=0)


def expert_policy(env_name: str):
    """Meta-World's scripted expert for a task."""
    from metaworld import policies

    words = env_name.removesuffix("-v3").split("-")
    return getattr(policies, "Sawyer" + "".join(w.capitalize() for w in words) + "V3Policy")()


def reset(env, spec: EpisodeSpec) -> np.ndarray:
    """Reset `env` to the spec's start; returns the observation (39,)."""
    env._last_rand_vec = np.asarray(spec.rand_vec, dtype=np.float64)
    env._freeze_rand_vec = True
    if not hasattr(env, "_insight_hand_home"):
        env._insight_hand_home = np.array(env.hand_init_pos, dtype=np.float64)
    env.hand_init_pos = env._insight_hand_home + np.asarray(spec.hand_offset)
    obs, _ = env.reset()
    return obs


def _valid(vec: np.ndarray) -> bool:
    return vec.size != 6 or np.linalg.norm(vec[:2] - vec[3:5]) >= _MIN_OBJ_GOAL_XY


class _Redrawn(Exception):
    """The environment's reset asked for another start vector: it rejects the frozen one."""


# Meta-World environments kept for `env_accepts` only, so that the check never touches the state
# of an environment that rolls out episodes (one per task, per process).
_CHECKERS = EnvCache()
# An accepted reset reads the frozen start vector a fixed few times (twice in Meta-World v3: the
# reset runs `reset_model` twice); one that rejects it re-draws forever.
_MAX_READS_PER_RESET = 16


def env_accepts(env_name: str, vec: np.ndarray) -> bool:
    """Whether the task's own reset keeps the start vector `vec`. Some tasks re-draw a start they
    reject by a rule of their own (sweep-into: the object 15 cm or more from its fixed goal, a
    rule `_valid` does not see exactly), and with the vector frozen that re-draw never ends."""
    env = _CHECKERS(env_name)
    reads = [0]
    frozen = np.asarray(vec, dtype=np.float64)

    def read() -> np.ndarray:
        reads[0] += 1
        if reads[0] > _MAX_READS_PER_RESET:
            raise _Redrawn
        return frozen.copy()

    env._last_rand_vec, env._freeze_rand_vec = frozen, True
    env._get_state_rand_vec = read  # an instance attribute: the class's method is back below
    try:
        env.reset()
        return True
    except _Redrawn:
        return False
    finally:
        del env._get_state_rand_vec


def _draw(low: np.ndarray, high: np.ndarray, rng: np.random.Generator, outside: bool,
          env_name: str, shift_scale: float = 1.0) -> np.ndarray:
    width = (_SHIFT_WIDEN * shift_scale) * (high - low)
    lo, hi = (low - width, high + width) if outside else (low, high)
    for _ in range(10_000):
        vec = rng.uniform(lo, hi)
        beyond = ((vec < low) | (vec > high)).any()
        if _valid(vec) and (beyond or not outside) and env_accepts(env_name, vec):
            return vec
    raise InsightError("reset range", "a drawable start state", f"box {low}..{high}")


def episode_spec(setting: str, index: int, rng: np.random.Generator, get_env,
                 tasks: tuple[str, ...] = (), shift_scale: float = 1.0) -> EpisodeSpec:
    """The `index`-th episode of a setting (tasks in turn), drawn with `rng`.

    `get_env(env_name)` returns an environment of that task (only its reset range is read).
    `tasks`: the policy's own training tasks (default: the setting's, `env_names`), each run with
    its own instruction (task id = its index); `ood` then draws from the in-distribution ranges.
    `shift_scale` scales how far `shift` goes: the widening of the box and the arm's offset.
    """
    names = list(tasks) if tasks else env_names(setting)
    env_name = names[index % len(names)]
    space = get_env(env_name)._random_reset_space
    vec = _draw(space.low, space.high, rng, setting == "shift", env_name, shift_scale)
    hand = _HAND_OFFSET * shift_scale
    offset = rng.uniform(-hand, hand, 3) if setting == "shift" else np.zeros(3)
    if tasks:
        task_id, instruction = names.index(env_name), env_name
    else:
        task_id, instruction = TRAIN_TASKS.index(OOD_TASKS.get(env_name, env_name)), ""
    return EpisodeSpec(env_name, task_id, tuple(float(v) for v in vec), tuple(float(v) for v in offset),
                       instruction)


def check_tasks(tasks: tuple[str, ...], name: str = "tasks") -> tuple[str, ...]:
    """A policy's training tasks: len(TRAIN_TASKS) distinct names from TASK_POOL (the policy's task
    embedding has that many rows), or () for the default."""
    tasks = tuple(tasks)
    if tasks and (len(tasks) != len(TRAIN_TASKS) or len(set(tasks)) != len(tasks)
                  or any(t not in TASK_POOL for t in tasks)):
        raise InsightError(name, f"{len(TRAIN_TASKS)} distinct tasks from {list(TASK_POOL)} (or none)",
                           list(tasks))
    return tasks


def env_names(setting: str) -> list[str]:
    """The tasks a setting cycles through."""
    if setting not in SETTINGS:
        raise InsightError("setting", f"one of {list(SETTINGS)}", setting)
    return list(OOD_TASKS) if setting == "ood" else list(TRAIN_TASKS)
