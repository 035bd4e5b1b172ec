"""insight_client: what a robot runtime or policy server imports to talk to the sidecar.

Needs only grpcio, protobuf and numpy; torch, zenoh, openpi and lerobot are optional and
imported lazily. Installed from the folder `client/` under this name.
"""

__version__ = "0.1.0"
