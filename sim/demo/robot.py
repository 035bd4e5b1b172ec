"""The robot side of `insight demo`, built on the real openpi-client (run in its own venv, numpy < 2):

    python -m insight_sim.demo.robot --port P --sidecar ADDR [--episodes N] [--setting S]
                                     [--mode gate|observe] [--seed 0]

Drives Meta-World (`insight_sim.tasks`) with `WebsocketClientPolicy`: every step sends the state,
gets an action chunk with the sidecar's help fields, and
- `gate` (default): executes the chunk unless it asks for help; a withheld chunk is replaced by
  one chunk of Meta-World's scripted expert, a STAND-IN for the person who answers the call;
- `observe`: executes every chunk and only records the decisions.
Each executed policy chunk is labelled from the simulator's privileged state
(`insight_sim.labels`: 1 = no progress), so the decisions can be compared with the labels. Each
episode is reported to the sidecar (EndEpisode with its outcome) and printed as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import uuid
from typing import Any

import numpy as np


def run_episode(policy: Any, env: Any, spec: Any, operator: Any, episode_id: str, mode: str,
                budget: int, robot_id: str) -> dict:
    from insight_sim.labels import ProgressAnnotator, potential, run_chunk
    from insight_sim.tasks import reset

    obs = reset(env, spec)
    annotator = ProgressAnnotator(potential(env))
    t, success = 0, False
    asked: list[int] = []  # policy steps that asked for help
    labels: list[int] = []  # per policy step: the label of its chunk if the policy's chunk ran, else -1
    fail_safe = decode_failed = 0
    state = b""  # the episode's state after its last scored step (for EndEpisode)
    while t < budget and not success:
        reply = policy.infer({"state": np.asarray(obs, np.float32), "task_id": spec.task_id,
                              "insight_robot_id": robot_id, "insight_episode_id": episode_id,
                              "insight_task": spec.env_name})
        step = len(labels)
        help_ = bool(reply["insight_help"])
        state = reply["insight_episode_state"] or state
        fail_safe += not bool(reply["insight_scored"])
        decode_failed += reply["insight_reason"] == "decode_failure"
        if help_:
            asked.append(step)
        by_operator = help_ and mode == "gate"
        obs, t, potentials, success = run_chunk(env, obs, reply["actions"], t, budget,
                                                act=operator.get_action if by_operator else None)
        label = annotator.label(potentials, success)
        labels.append(-1 if by_operator else label)
    ran = [(s, lab) for s, lab in enumerate(labels) if lab >= 0]
    return {
        "episode": episode_id, "task": spec.env_name, "outcome": "success" if success else "failure",
        "steps": len(labels), "help_steps": len(asked),
        "first_help_step": asked[0] if asked else None, "env_steps": t,
        "operator_chunks": sum(lab < 0 for lab in labels),
        "label_help_steps": sum(lab for _, lab in ran),  # executed policy chunks without progress
        "label_help_and_asked": sum(lab for s, lab in ran if s in asked),  # observe mode only
        "fail_safe_steps": fail_safe, "decode_failures": decode_failed, "episode_state": state,
    }


def main(argv: list[str] | None = None) -> int:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from insight_client.grpc_client import HelpClient
    from insight_sim.tasks import EnvCache, episode_spec, expert_policy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--sidecar", required=True, help="gRPC host:port, for EndEpisode")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--setting", choices=["in_distribution", "shift", "ood"], default="in_distribution")
    ap.add_argument("--mode", choices=["gate", "observe"], default="gate")
    ap.add_argument("--budget", type=int, default=150, help="environment steps per episode")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    policy = WebsocketClientPolicy(args.host, args.port)
    envs, rng = EnvCache(), np.random.default_rng(args.seed)
    robot = "demo-robot"
    with HelpClient(args.sidecar, deadline_s=2.0) as sidecar:
        for i in range(args.episodes):
            spec = episode_spec(args.setting, i, rng, envs)
            episode = f"demo-{uuid.uuid4().hex[:8]}"
            row = run_episode(policy, envs(spec.env_name), spec, expert_policy(spec.env_name), episode,
                              args.mode, args.budget, robot)
            summary = sidecar.end_episode(robot, episode, row["outcome"], row.pop("episode_state"))
            row.update(setting=args.setting, mode=args.mode, sidecar_flags=summary.episode.flags)
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
