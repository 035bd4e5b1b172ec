"""Automatic labels from the simulator's privileged state.

Weak label (episode): failure iff the task was not solved within the step budget.

Strong label (step), "this step does not contribute to task progress": the annotator reads the
privileged task state after every executed action and scores progress as the potential

    phi = -(|tcp - object| + 2 * |object - goal|)         (metres; object = the task's handle or
                                                           body, goal = the environment's target)

A step (one executed chunk) is labelled help (1) iff the task was not yet solved before it, it
did not solve the task, and it did not raise phi above the best value reached earlier in the
episode by at least `MIN_PROGRESS` (1 cm). So standing still, moving away, oscillating back to
ground already covered, or executing a zero chunk after a decode failure are help steps; every
step that brings the arm closer to the object or the object closer to the goal than ever before
is not. The rule is deterministic (it sees only simulator state) and needs no tuning per task.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

MIN_PROGRESS = 0.01  # metres of potential a step must gain over the best so far
GOAL_WEIGHT = 2.0  # object-to-goal distance counts double: it is the task itself


def potential(env) -> float:
    """phi of the environment's current state (privileged: true positions, not observations)."""
    tcp = np.asarray(env.tcp_center, dtype=np.float64)
    obj = np.asarray(env._get_pos_objects(), dtype=np.float64)[:3]
    goal = np.asarray(env._target_pos, dtype=np.float64)
    return -float(np.linalg.norm(tcp - obj) + GOAL_WEIGHT * np.linalg.norm(obj - goal))


class ProgressAnnotator:
    """Step labels for one episode, fed with each step's potentials and success flags."""

    def __init__(self, start_potential: float):
        self.best = start_potential
        self.solved = False

    def label(self, potentials: list[float], solved_after: bool) -> int:
        """1 (help) or 0 for a step whose executed actions reached `potentials`."""
        was_solved = self.solved
        gained = max(potentials) - self.best if potentials else 0.0
        self.best = max(self.best, *potentials) if potentials else self.best
        self.solved = self.solved or solved_after
        if was_solved or solved_after:
            return 0
        return int(gained < MIN_PROGRESS)


def run_chunk(env, obs: Any, actions: Sequence[Any], t: int, budget: int,
              act: Callable[[Any], Any] | None = None) -> tuple[Any, int, list[float], bool]:
    """Execute a chunk's actions until the step budget or success.

    `act(obs)`, when given, replaces each of the chunk's actions (a scripted operator acting for
    as many steps as the chunk has). Returns the last observation, the new step count, the
    potential after every executed action (what `ProgressAnnotator.label` reads) and whether the
    task was solved.
    """
    potentials: list[float] = []
    for action in actions:
        if t >= budget:
            break
        obs, _, _, _, info = env.step(np.clip(act(obs) if act else action, -1.0, 1.0))
        t += 1
        potentials.append(potential(env))
        if info["success"]:
            return obs, t, potentials, True
    return obs, t, potentials, False
