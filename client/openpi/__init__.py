"""insight_client.openpi: the robot side's openpi integration (`pip install 'insight-sidecar[openpi]'`).

- `contract`: the official release's openpi output -> features (`features_from_openpi`).
- `msgpack`: openpi's wire format (msgpack frames, numpy arrays as tagged maps; the third-party
  `msgpack` is imported when called).
- `policy`: `HelpGatedPolicy`, openpi's policy interface gated by the sidecar.
- `server`: `PolicyServer`, any such policy over openpi's websocket protocol (`insight openpi-serve`).
"""
