"""Episode starts a task's own reset rejects are drawn again (a frozen start it rejects would make
Meta-World re-draw forever), and the profiles whose builds finished draw the same starts as before."""

from __future__ import annotations

import numpy as np
import pytest

NO_SIM = "the sim extra is not installed (pip install 'insight-sidecar[sim]')"
pytest.importorskip("metaworld", reason=NO_SIM)

from insight_sim import tasks as tasks_module  # noqa: E402
from insight_sim.build import PROFILES  # noqa: E402
from insight_sim.tasks import SETTINGS, EnvCache, env_accepts, episode_spec, make_env  # noqa: E402


def demo_specs(profile: str, n: int | None = None):
    """The starts of a profile's demonstrations, in order (as `insight_sim.demos` draws them)."""
    cfg = PROFILES[profile]
    rng, envs = np.random.default_rng([cfg.seed, 0xDE70]), EnvCache()
    count = n or cfg.demos_per_task * 4
    return [episode_spec("in_distribution", i, rng, envs, cfg.tasks) for i in range(count)]


def test_a_start_sweep_into_rejects_is_drawn_again(monkeypatch):
    """The mixed profile's demonstration 135 (seed 0) was a sweep-into start 0.14991 m from the task's
    fixed goal: its reset re-drew forever (the build hung there). It is now drawn again."""
    with monkeypatch.context() as m:
        m.setattr(tasks_module, "env_accepts", lambda env_name, vec: True)
        before = demo_specs("mixed", 136)
    after = demo_specs("mixed", 136)
    assert before[135].env_name == after[135].env_name == "sweep-into-v3"
    goal = make_env("sweep-into-v3").goal
    assert np.linalg.norm(np.array(before[135].rand_vec[:2]) - goal[:2]) < 0.15
    assert not env_accepts("sweep-into-v3", np.array(before[135].rand_vec))
    assert env_accepts("sweep-into-v3", np.array(after[135].rand_vec))
    assert before[:135] == after[:135]  # the starts before it are untouched


@pytest.mark.heavy  # every start of two full builds, each checked by a reset: about a minute each
@pytest.mark.parametrize("profile", ["default", "pi0fast-like"])
def test_the_finished_profiles_draw_the_same_starts(monkeypatch, profile):
    """Every start the default and pi0fast-like builds drew, the tasks' resets accept: the check
    changes none of them, so those builds (and the results on them) rebuild as they were."""
    cfg = PROFILES[profile]
    drawn = {}
    for check in (False, True):
        with monkeypatch.context() as m:
            if not check:
                m.setattr(tasks_module, "env_accepts", lambda env_name, vec: True)
            specs = demo_specs(profile)
            envs = EnvCache()
            for setting in SETTINGS:  # every episode of the build, drawn as insight_sim.collect does
                rngs = (np.random.default_rng([cfg.seed, SETTINGS.index(setting), i])
                        for i in range(getattr(cfg, setting)))
                specs += [episode_spec(setting, i, rng, envs, cfg.tasks) for i, rng in enumerate(rngs)]
            drawn[check] = specs
    assert drawn[True] == drawn[False]


def test_shift_scale_narrows_the_shift_and_is_bounded():
    """`shift_scale` 0.5: the shifted starts lie within a quarter of the range beyond it (not half),
    still outside it, and the arm within 2.5 cm; the scale is refused outside (0, 1]."""
    from insight_core.errors import InsightError
    from insight_sim.build import BuildConfig

    envs = EnvCache()
    space = envs("push-v3")._random_reset_space
    width = space.high - space.low
    for i in range(0, 40, 4):  # push-v3 is every fourth episode
        spec = episode_spec("shift", i, np.random.default_rng([0, 1, i]), envs, (), 0.5)
        vec, hand = np.array(spec.rand_vec), np.array(spec.hand_offset)
        assert spec.env_name == "push-v3"
        reach = 0.25 * width + 1e-12
        assert (vec >= space.low - reach).all() and (vec <= space.high + reach).all()
        assert ((vec < space.low) | (vec > space.high)).any() and (np.abs(hand) <= 0.025).all()
    for bad in (0.0, 1.5):
        with pytest.raises(InsightError, match="shift_scale"):
            BuildConfig(shift_scale=bad)
