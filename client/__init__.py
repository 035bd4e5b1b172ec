"""insight_client: what a robot runtime or policy server imports to talk to the sidecar.

Needs only grpcio, protobuf and numpy; torch, zenoh, msgpack/websockets, transformers and lerobot
are optional and imported lazily by the modules that use them. Installed from the folder
`client/` under this name.

- `grpc_client.HelpClient`, `aio_client.AsyncHelpClient`, `zenoh_client.ZenohHelpClient`: one
  `decision.HelpDecision` per step within a deadline, with an explicit fail-safe policy.
- `payload` (request builders), `logits` / `logits_torch` (full-vocabulary logits -> top-K
  payload), `openpi.contract` (the official release's openpi output -> features).
- `hf.InsightLogitsProcessor` (transformers), `lerobot_adapter.Pi0FastCapture` (LeRobot pi0-FAST).
- `openpi.policy.HelpGatedPolicy`, `openpi.server.PolicyServer` (`insight openpi-serve`), and
  `openpi.msgpack` (openpi's wire format): the `openpi/` subpackage.
"""

__version__ = "0.1.0"
