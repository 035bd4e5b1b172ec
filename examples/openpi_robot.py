"""A robot loop on the real openpi-client, talking to `insight openpi-serve` (the policy server
gated by the sidecar). Runs where openpi-client is installed (it needs numpy < 2):

    insight serve --model CKPT &
    insight openpi-serve --policy my_package.policies:make --port 8000 --sidecar 127.0.0.1:50051 &
    python examples/openpi_robot.py --host 127.0.0.1 --port 8000

Every reply carries scalar help fields (`insight_help`, `insight_scored`, `insight_reason`,
`insight_probability`, `insight_model_version`, ...). The loop gates each chunk BEFORE the
`ActionChunkBroker` would hand out its actions: a chunk that asks for help is withheld whole.
"""

from __future__ import annotations

import argparse
import json
import uuid

import numpy as np
from openpi_client import websocket_client_policy


def main(host: str, port: int, steps: int = 5) -> None:
    policy = websocket_client_policy.WebsocketClientPolicy(host, port)
    horizon = int(policy.get_server_metadata().get("action_horizon", 1))
    episode = uuid.uuid4().hex[:12]
    state = np.zeros(4, np.float32)  # your robot's observation
    for step in range(steps):
        reply = policy.infer({"state": state, "prompt": "reach the target",
                              "insight_robot_id": "arm-1", "insight_episode_id": episode})
        if reply["insight_help"]:  # withhold the whole chunk and ask a person
            print(json.dumps({"step": step, "withheld": True, "reason": reply["insight_reason"],
                              "scored": bool(reply["insight_scored"])}))
            continue
        for action in reply["actions"][:horizon]:
            state = state + 0.01 * np.asarray(action[:4], np.float32)  # send `action` to the robot here
        print(json.dumps({"step": step, "withheld": False,
                          "probability": float(reply["insight_probability"])}))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    args = ap.parse_args()
    main(args.host, args.port)
