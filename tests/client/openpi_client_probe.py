"""Run by the venv that holds the real `openpi-client` (numpy < 2): `python openpi_client_probe.py
HOST PORT`. Talks to our openpi-style server the way a robot does and prints one JSON summary."""

import json
import sys
import urllib.request

import numpy as np
from openpi_client import action_chunk_broker, websocket_client_policy

host, port = sys.argv[1], int(sys.argv[2])
with urllib.request.urlopen(f"http://{host}:{port}/healthz", timeout=10) as r:
    health = [r.status, r.read().decode().strip()]
policy = websocket_client_policy.WebsocketClientPolicy(host, port)
meta = policy.get_server_metadata()
obs = {"state": np.array([0.1, 0.2, 0.3, 0.4], np.float32), "prompt": "reach the puck",
       "insight_robot_id": "openpi-real", "insight_episode_id": "ep-real-1"}
out = policy.infer(obs)
failed = policy.infer({**obs, "state": np.array([-1.0, 0, 0, 0], np.float32)})
horizon = int(meta["action_horizon"])
broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=horizon)
steps = [broker.infer({**obs, "insight_episode_id": "ep-real-2"}) for _ in range(2 * horizon)]
print(json.dumps({
    "numpy": np.__version__, "health": health, "metadata": meta,
    "keys": sorted(out), "actions_shape": list(out["actions"].shape),
    "actions_dtype": str(out["actions"].dtype),
    "help_types": {k: type(v).__name__ for k, v in out.items() if k.startswith("insight_")},
    "help": bool(out["insight_help"]), "scored": bool(out["insight_scored"]),
    "reason": out["insight_reason"], "model_version": out["insight_model_version"],
    "step_index": int(out["insight_step_index"]), "failed_reason": failed["insight_reason"],
    "failed_help": bool(failed["insight_help"]),
    "server_timing": sorted(out["server_timing"]), "policy_timing": sorted(out["policy_timing"]),
    "broker_action_shapes": [list(s["actions"].shape) for s in steps],
    "broker_step_indices": [int(s["insight_step_index"]) for s in steps],
}))
