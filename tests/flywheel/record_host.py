"""A real sidecar process that records: a ScoringCore with a Recorder behind a gRPC server on
127.0.0.1 port 0. Run as `python -m tests.flywheel.record_host MODEL DIR [MAX_BYTES]`; prints one
JSON line `{"grpc_port": N}` when serving, then serves until killed (the kill -9 test's target).
`insight serve --record DIR` does the same once the flag is wired into the sidecar.
"""

from __future__ import annotations

import json
import sys
import threading

from prometheus_client import CollectorRegistry

from insight_core.scoring import Scorer
from insight_server.grpc_server import GrpcOptions, build_grpc_server
from insight_server.metrics import Metrics
from insight_server.models import ModelHolder
from insight_server.recorder import Recorder
from insight_server.service import CoreConfig, ScoringCore


def main(model: str, directory: str, max_bytes: str = str(1 << 30)) -> None:
    registry = CollectorRegistry()
    metrics = Metrics(registry)
    core = ScoringCore(ModelHolder(Scorer.from_checkpoint(model), model, metrics), metrics, CoreConfig())
    # Small, often-closed segments so that a kill lands among closed and open ones.
    core.recorder = Recorder(directory, int(max_bytes), registry, "0", segment_s=0.5)
    _, port = build_grpc_server(core, GrpcOptions(address="127.0.0.1:0"))
    print(json.dumps({"grpc_port": port}), flush=True)
    threading.Event().wait()


if __name__ == "__main__":
    main(*sys.argv[1:])
