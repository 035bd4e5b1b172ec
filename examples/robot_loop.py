"""A robot control loop gated by the sidecar: the code a policy server copies.

    python examples/robot_loop.py --sidecar 127.0.0.1:50051 [--steps 20]

Each step the policy decodes its action tokens (here a stand-in: random full-vocabulary logits on
the policy's device), the top-K payload is built ON that device (`top_k_payload_torch`: 32 floats
per token leave it), and `HelpClient.decide` answers within the control loop's deadline. A chunk
is executed only when the decision is not `help`; when the sidecar cannot answer in time the
fail-safe decides (`ask_for_help`: withhold), and the decision says so (`scored=False`).
"""

from __future__ import annotations

import argparse
import json
import uuid

import torch

from insight_client.grpc_client import HelpClient
from insight_client.logits_torch import top_k_payload_torch

VOCAB = 2048  # a FAST-sized action vocabulary; pi0-FAST's PaliGemma has 257,152
TOKENS = 30  # generated tokens per step: "Action: " (3) + FAST tokens + "|" <eos> (2)


def decode_step(generator: torch.Generator, device: str) -> torch.Tensor:
    """Stand-in for a policy's decoding loop: the logits each generated token was chosen from."""
    return torch.randn(TOKENS, VOCAB, generator=generator, device=device) * 3  # (T, V)


def main(sidecar: str, steps: int = 20, device: str = "cpu", deadline_s: float = 0.05) -> list[dict]:
    generator = torch.Generator(device=device).manual_seed(0)
    robot, episode = "example-robot", uuid.uuid4().hex[:12]
    rows = []
    with HelpClient(sidecar, deadline_s=deadline_s, fail_safe="ask_for_help") as client:
        client.start_episode(robot, episode, task="pick up the cup")
        for step in range(steps):
            payload = top_k_payload_torch(decode_step(generator, device))
            decision = client.decide(payload.request(robot, episode, step))
            executed = not decision.help  # withhold the chunk when help is asked (or the fail-safe says so)
            rows.append({"step": step, "executed": executed, **decision.as_dict()})
        summary = client.end_episode(robot, episode, "unknown")
    print(json.dumps({"episode": episode, "steps": summary.episode.steps, "flags": summary.episode.flags}))
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sidecar", default="127.0.0.1:50051")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    for row in main(args.sidecar, args.steps, args.device):
        print(json.dumps(row))
