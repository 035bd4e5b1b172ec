"""`python -m insight_server.probe`: exit 0 when the sidecar's grpc.health.v1 answers SERVING.

For container health checks and Kubernetes exec probes: kubelet's native gRPC probe cannot speak
TLS, so a sidecar serving TLS is probed with this. The health service needs no token. Settings
(flags, else environment): --address ($INSIGHT_PROBE_ADDRESS, default 127.0.0.1:50051), --ca
($INSIGHT_PROBE_CA: TLS, verifying the server by this CA), --server-name ($INSIGHT_PROBE_SERVER_NAME:
the name the certificate carries, when it does not list 127.0.0.1), --cert/--key
($INSIGHT_PROBE_CERT/_KEY: a client certificate under mutual TLS), --timeout (seconds, 2).
"""

from __future__ import annotations

import argparse
import os
import sys


def check(address: str, ca: str | None = None, server_name: str | None = None, cert: str | None = None,
          key: str | None = None, timeout_s: float = 2.0) -> bool:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from insight_client.grpc_client import channel_credentials

    if ca is None and cert is None:
        channel = grpc.insecure_channel(address)
    else:
        options = [("grpc.ssl_target_name_override", server_name)] if server_name else []
        channel = grpc.secure_channel(address, channel_credentials(ca, cert, key), options=options)
    with channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(),
                                                              timeout=timeout_s)
        except grpc.RpcError as e:
            print(f"probe: {address}: {e.code().name}: {e.details()}", file=sys.stderr)
            return False
    return reply.status == health_pb2.HealthCheckResponse.SERVING


def main(argv: list[str] | None = None) -> int:
    env = os.environ.get
    p = argparse.ArgumentParser(prog="python -m insight_server.probe", description=__doc__.split("\n")[0])
    p.add_argument("--address", default=env("INSIGHT_PROBE_ADDRESS", "127.0.0.1:50051"))
    p.add_argument("--ca", default=env("INSIGHT_PROBE_CA"))
    p.add_argument("--server-name", default=env("INSIGHT_PROBE_SERVER_NAME"))
    p.add_argument("--cert", default=env("INSIGHT_PROBE_CERT"))
    p.add_argument("--key", default=env("INSIGHT_PROBE_KEY"))
    p.add_argument("--timeout", type=float, default=2.0)
    a = p.parse_args(argv)
    return 0 if check(a.address, a.ca, a.server_name, a.cert, a.key, a.timeout) else 1


if __name__ == "__main__":
    sys.exit(main())
