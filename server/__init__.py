"""insight_server: the sidecar service (transports, sessions, batching, metrics, `insight serve`).

Thin translators over insight_core. Installed from the folder `server/` under this name.
"""
