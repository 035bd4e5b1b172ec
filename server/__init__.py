"""insight_server: the sidecar service (transports, episode states, batching, metrics, `insight serve`).

Thin translators over insight_core. Installed from the folder `server/` under this name.
"""
