"""The `mixed` profile (issue 30 item 3): its task lists, its second (Sim-OOD) policy, the targets
its build records, and (heavy) a small rebuild that is bit-identical."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from insight_cli.main import main
from insight_core.errors import InsightError
from insight_core.research.datasets import read_dataset
from insight_sim.build import MIXED, PROFILES, SMALL_PROFILES, BuildConfig, mixed_targets
from insight_sim.collect import CollectConfig
from insight_sim.tasks import OOD_TASKS, TRAIN_TASKS, EnvCache, EpisodeSpec, episode_spec


def test_the_profile_trains_other_tasks_and_a_second_policy_on_held_out_ones():
    assert PROFILES["mixed"] is MIXED and SMALL_PROFILES["mixed"].tasks == MIXED.tasks
    assert "drawer-open-v3" not in MIXED.tasks and len(MIXED.tasks) == 4
    assert MIXED.ood_policy_tasks == tuple(OOD_TASKS) and not set(MIXED.tasks) & set(MIXED.ood_policy_tasks)
    assert (MIXED.horizon, MIXED.fast_scale, MIXED.fast_relaxed_decoding) == (10, 40.0, True)
    # the other profiles keep the one policy and the default tasks
    assert PROFILES["default"].tasks == () and PROFILES["pi0fast-like"].ood_policy_tasks == ()


@pytest.mark.parametrize("tasks", [("push-v3",), ("push-v3",) * 4, ("push-v3", "a", "b", "c")])
def test_a_bad_task_list_is_refused(tasks):
    with pytest.raises(InsightError, match="tasks"):
        BuildConfig(tasks=tasks)
    with pytest.raises(InsightError, match="tasks"):
        CollectConfig(policy="p", setting="ood", episodes=1, tasks=tasks)


def test_the_ood_policy_may_not_train_on_the_first_policys_tasks():
    with pytest.raises(InsightError, match="ood_policy_tasks"):
        BuildConfig(ood_policy_tasks=("push-v3", "door-close-v3", "window-open-v3", "push-wall-v3"))


def test_own_task_lists_give_own_instructions_and_the_default_is_unchanged():
    envs = EnvCache()
    for i in range(4):
        own = episode_spec("ood", i, np.random.default_rng([0, 2, i]), envs, tuple(OOD_TASKS))
        assert (own.env_name, own.task_id, own.instructed) == (list(OOD_TASKS)[i], i, list(OOD_TASKS)[i])
        assert own.hand_offset == (0.0, 0.0, 0.0)
        old = episode_spec("ood", i, np.random.default_rng([0, 2, i]), envs)
        assert old.env_name == own.env_name and old.rand_vec == own.rand_vec  # same draw, other instruction
        assert old.instructed == OOD_TASKS[old.env_name] and old.instruction == ""
    shifted = episode_spec("shift", 3, np.random.default_rng(1), envs, MIXED.tasks)
    assert shifted.env_name == "sweep-into-v3" and shifted.task_id == 3 and any(shifted.hand_offset)
    with pytest.raises(InsightError, match="env_name"):
        EpisodeSpec("reach-v3", 0, (0.0,))
    assert TRAIN_TASKS[EpisodeSpec("push-v3", 0, (0.0,)).task_id] == "push-v3"


def test_targets_are_checked_per_task_and_per_setting():
    def setting(rates):
        return {"success_rate_by_task": rates}

    figures = {s: {"fast_tokens_per_decoded_step": {"median": m}} for s, m in
               (("in_distribution", 30.0), ("shift", 25.0), ("ood", 24.0))}
    good = {"in_distribution": setting({"a": 0.5, "b": 0.3}), "shift": setting({"a": 0.2, "b": 0.11})}
    t = mixed_targets(good, figures)
    assert t["all_met"] and t["decoded_fast_tokens_median"]["ood"] == 24.0
    easy = {"in_distribution": setting({"a": 0.9, "b": 0.5}), "shift": setting({"a": 0.2, "b": 0.6})}
    t = mixed_targets(easy, {**figures, "ood": {"fast_tokens_per_decoded_step": {"median": 12.0}}})
    assert t["met"] == {"in_distribution_task_success": False, "shift_task_success": False,
                        "fast_tokens_median": False} and not t["all_met"]


def _digests(folder: Path) -> dict[str, str]:
    """sha256 of every file of a build (weights, tokenizers, every dataset table) but the three JSON
    records that hold wall times or the build's own path (compared apart, without those)."""
    skip = {"build.json", "policy.json", "dataset.json"}
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name not in skip and "parts" not in p.parts}


def _without(doc, keys: set[str]):
    if isinstance(doc, dict):
        return {k: _without(v, keys) for k, v in doc.items() if k not in keys}
    return [_without(v, keys) for v in doc] if isinstance(doc, list) else doc


def _records(folder: Path) -> dict[str, object]:
    """Every JSON record of a build without its wall times, the policy folder's path and the
    number of worker processes."""
    return {str(p.relative_to(folder)): _without(json.loads(p.read_text()),
                                                   {"wall_times", "train_seconds", "policy", "workers"})
            for p in sorted(folder.rglob("*.json")) if "parts" not in p.parts}


@pytest.mark.slow
@pytest.mark.heavy  # two small builds, each training two policies: 35-70 s each here
def test_a_small_mixed_build_is_bit_identical_when_rebuilt(tmp_path: Path):
    """Rebuilt with one worker (its two policies one after the other) instead of two (the
    policies at once, one process each): the same files, bit for bit."""
    records = []
    for name, workers in (("a", "2"), ("b", "1")):
        out = tmp_path / name
        assert main(["sim", "build", "--profile", "mixed", "--small", "--out", str(out), "--quiet",
                     "--workers", workers]) == 0
        records.append((out, json.loads((out / "build.json").read_text())))
    (a, ra), (b, _) = records
    assert _digests(a) == _digests(b) and len(_digests(a)) >= 12
    assert (a / "policy_ood" / "policy.safetensors").is_file()
    assert _records(a) == _records(b) and len(_records(a)) == 10
    assert ra["profile"] == "mixed" and ra["train_tasks"] == list(MIXED.tasks)
    assert ra["ood_tasks"] == list(OOD_TASKS) and ra["ood_policy_training"]["bc"]["seed"] == 1
    assert set(ra["targets"]["met"]) == {"in_distribution_task_success", "shift_task_success",
                                         "fast_tokens_median"}
    for setting, tasks, policy in (("in_distribution", MIXED.tasks, "policy"),
                                   ("shift", MIXED.tasks, "policy"), ("ood", tuple(OOD_TASKS), "policy_ood")):
        eps = read_dataset(a / "datasets" / setting).episodes
        assert {ep.task for ep in eps} <= set(tasks) and {ep.policy_id for ep in eps} == {policy}
