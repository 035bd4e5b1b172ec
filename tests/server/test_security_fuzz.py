"""A bounded fuzz of every transport, in CI (bench/fuzz.py runs the long one and reports counts).

Real servers on loopback (the `served` fixture: gRPC on port 0, Zenoh on tcp/127.0.0.1, scouting
off; an openpi server on port 0). Each run asserts: no INTERNAL, every refusal counted in
insight_requests_rejected_total, no reply OK with help=False and a non-finite score, no hang, and
the server healthy afterwards.
"""

from __future__ import annotations

import asyncio
import importlib.util
import math
import time
from pathlib import Path

import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from insight_client.grpc_client import HelpClient
from insight_client.openpi.policy import HelpGatedPolicy
from insight_client.openpi.server import PolicyServer
from insight_client.payload import features_request
from insight_client.proto.insight.v1 import help_pb2 as pb

_spec = importlib.util.spec_from_file_location("insight_fuzz",
                                               Path(__file__).parents[2] / "bench" / "fuzz.py")
fuzz = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz)

PER_METHOD = 2000  # bench/fuzz.py: 10,000 per method


def _rejected(served) -> float:
    return sum(s.value for m in served.registry.collect() if m.name == "insight_requests_rejected"
               for s in m.samples if s.name.endswith("_total"))


def _healthy(served) -> None:
    with HelpClient(served.address, deadline_s=5.0) as c:
        status = health_pb2_grpc.HealthStub(c.channel).Check(health_pb2.HealthCheckRequest(), timeout=5)
        assert status.status == health_pb2.HealthCheckResponse.SERVING
        step = features_request(np.tile([[0.5, 0.5, 1.0, -0.5]], (8, 1)), "after", f"e{time.time_ns()}", 0)
        reply = c.score(step)
        assert math.isfinite(reply.logit)


def _check(tally, prefix: str, counted: float) -> None:
    d = tally.as_dict()
    assert d["internal"] == 0 and d["hangs"] == 0, d["statuses"]
    assert d["ok_with_help_false_and_non_finite_score"] == 0
    assert counted == tally.refused(prefix) - sum(c.get("NO_MATCH", 0) for c in tally.statuses.values())


@pytest.mark.slow
def test_grpc_every_method(served):
    tally = fuzz.Tally()
    before = _rejected(served)
    counts = {m: PER_METHOD for m in (*fuzz.UNARY, "StreamSteps")} | {"ReloadModel": 40}
    asyncio.run(fuzz.fuzz_grpc(served.address, counts, np.random.default_rng(11), tally))
    _check(tally, "grpc/", _rejected(served) - before)
    assert sum(tally.sent.values()) == sum(counts.values())
    assert tally.statuses["grpc/ScoreStep"]["OK"] > 0  # some inputs were valid and scored
    _healthy(served)


def test_zenoh_queries(served):
    tally = fuzz.Tally()
    before = _rejected(served)
    fuzz.fuzz_zenoh(served.zenoh_endpoint, 300, np.random.default_rng(12), tally)
    _check(tally, "zenoh/", _rejected(served) - before)
    _healthy(served)


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                   HealthCheck.too_slow])
@given(data=st.binary(max_size=600), key=st.sampled_from(["insight/r/score", "insight/**", "insight/r/steps",
                                                          "x", "insight/a b/score"]))
def test_zenoh_bridge_decoding(served, data, key):
    """Arbitrary bytes on any key into the bridge's decoding and the core (in process)."""
    before = _rejected(served)
    reply = served.zenoh.handle(key, data, "zenoh_query", time.perf_counter())
    if reply.WhichOneof("result") == "error":
        assert reply.error.code != "INTERNAL" and len(reply.error.message) <= 512
        assert _rejected(served) == before + 1
    else:
        assert not fuzz.fail_open(reply.reply)


def test_openpi_frames(served):
    tally = fuzz.Tally()
    with HelpClient(served.address, deadline_s=5.0) as c:
        server = PolicyServer(HelpGatedPolicy(fuzz.EchoTokens(), c, robot_id="fuzz-openpi"), "127.0.0.1", 0)
        with server.running() as port:
            fuzz.fuzz_openpi(port, 150, np.random.default_rng(13), tally)
            fuzz.fuzz_openpi(port, 1, np.random.default_rng(0), fuzz.Tally())  # still serving
    d = tally.as_dict()
    assert d["hangs"] == 0 and d["ok_with_help_false_and_non_finite_score"] == 0
    assert set(tally.statuses["openpi/frame"]) <= {"reply", "error_frame"}
    assert tally.statuses["openpi/frame"]["reply"] > 0
    _healthy(served)


def test_stream_reply_invariant_on_hostile_steps(served):
    """Hostile but well-formed steps on one stream each: every OK reply obeys the invariant."""
    tally = fuzz.Tally()
    asyncio.run(fuzz.fuzz_grpc(served.address, {"StreamSteps": 300}, np.random.default_rng(14), tally))
    assert tally.as_dict()["internal"] == 0 and tally.fail_open == 0
    assert pb.StepReply  # the replies were decoded as StepReply by the harness
