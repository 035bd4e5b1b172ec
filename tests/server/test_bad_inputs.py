"""The bad-input table: each case gets its documented status and a message naming the field,
the server keeps serving after all of them, and every reject is counted by reason."""

from __future__ import annotations

import uuid

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request, float_array, top_k_request
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.zenoh_client import ZenohCallError, ZenohHelpClient

OK = np.tile(np.array([[0.5, 0.4, 1.0, -0.3]], np.float32), (10, 1))  # (10, 4) valid features


def _feat(values) -> pb.StepRequest:
    return features_request(values, "bad-robot", uuid.uuid4().hex, 0)


def _with_array(**kw) -> pb.StepRequest:
    req = _feat(OK)
    arr = req.features.values
    for k, v in kw.items():
        if k == "shape":
            del arr.shape[:]
            arr.shape.extend(v)
        else:
            setattr(arr, k, v)
    return req


def _topk(t_raw: int, k: int, descending: bool = True) -> pb.StepRequest:
    z = np.linspace(5, -5, k, dtype=np.float32)[None].repeat(t_raw, 0)  # (T_raw, K) descending
    if not descending:
        z = z[:, ::-1]
    return top_k_request(z, np.full(t_raw, 6.0, np.float32), np.ones(t_raw, np.float32),
                         "bad-robot", uuid.uuid4().hex, 0)


def _nan():
    x = OK.copy()
    x[3, 2] = np.nan
    return _feat(x)


def _inf():
    x = OK.copy()
    x[1, 0] = np.inf
    return _feat(x)


def _no_payload():
    return pb.StepRequest(robot_id="bad-robot", episode_id="e", step_index=0)


# (id, request, status, text in the message, reject reason). Comments say what each tests.
CASES = [
    ("nan", _nan(), "INVALID_ARGUMENT", "features.values: expected no NaN", "invalid_argument"),
    ("inf", _inf(), "INVALID_ARGUMENT", "features.values: expected no +inf", "invalid_argument"),
    # a [T, 3] array where [T, 4] features are expected
    ("wrong_width", _feat(OK[:, :3]), "INVALID_ARGUMENT", "shape (T, 4)", "invalid_argument"),
    # a rank-1 shape declared for a rank-2 array
    ("wrong_rank", _with_array(shape=[40]), "INVALID_ARGUMENT", "features.values.shape: expected 2",
     "invalid_argument"),
    # declared [10, 4] = 160 bytes, sent 159
    ("short_bytes", _with_array(data=OK.tobytes()[:-1]), "INVALID_ARGUMENT",
     "features.values.data: expected 160 bytes", "invalid_argument"),
    ("dtype_unset", _with_array(dtype=pb.DTYPE_UNSPECIFIED), "INVALID_ARGUMENT",
     "features.values.dtype: expected DTYPE_FLOAT32", "invalid_argument"),
    # 257 trimmed tokens > max_tokens 256
    ("too_many_features", _feat(np.tile(OK[:1], (257, 1))), "INVALID_ARGUMENT", "max_tokens = 256",
     "invalid_argument"),
    # 262 raw tokens = 257 after the 3 + 2 trim
    ("too_many_raw_tokens", _topk(262, 30), "INVALID_ARGUMENT", "tokens: expected at most max_tokens",
     "invalid_argument"),
    # top-10 logits where the contract needs 30
    ("k_below_contract", _topk(20, 10), "INVALID_ARGUMENT", "top_k: expected >= 30", "invalid_argument"),
    ("not_descending", _topk(20, 30, descending=False), "INVALID_ARGUMENT", "descending",
     "invalid_argument"),
    # no oneof arm set (or one this server does not know)
    ("unknown_form", _no_payload(), "INVALID_ARGUMENT", "payload: expected one of", "invalid_argument"),
    ("robot_id_slash", features_request(OK, "a/b", "e", 0), "INVALID_ARGUMENT", "robot_id",
     "invalid_argument"),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_step_over_grpc(served, case):
    _, request, code, text, reason = case
    before = served.counter("insight_requests_rejected_total", reason=reason)
    with HelpClient(served.address, deadline_s=1.0) as c, pytest.raises(grpc.RpcError) as err:
        c.score(request)
    assert err.value.code().name == code
    assert text in err.value.details()
    assert "Traceback" not in err.value.details()
    assert served.counter("insight_requests_rejected_total", reason=reason) == before + 1


@pytest.mark.parametrize("case", CASES[:6], ids=[c[0] for c in CASES[:6]])
def test_bad_step_over_zenoh(served, case):
    _, request, code, text, reason = case
    before = served.counter("insight_requests_rejected_total", reason=reason)
    with ZenohHelpClient(served.zenoh_endpoint, deadline_s=2.0) as z:
        z.wait_ready()
        with pytest.raises(ZenohCallError) as err:
            z.score(request)
    assert (err.value.code, err.value.reason) == (code, reason)
    assert text in err.value.message
    assert served.counter("insight_requests_rejected_total", reason=reason) == before + 1


def test_oversized_message(served):
    """gRPC's own receive limit (4 MiB) refuses it before the servicer (so it is not counted)."""
    big = np.zeros((300_000, 4), np.float32)  # 4.8 MB
    # a generous deadline: sending 4.8 MB over loopback on a loaded machine can take longer than 1 s
    client = HelpClient(served.address, max_message_bytes=16 << 20, deadline_s=30.0)
    with client as c, pytest.raises(grpc.RpcError) as err:
        c.score(_feat(big))
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_oversized_and_undecodable_over_zenoh(served):
    with ZenohHelpClient(served.zenoh_endpoint, deadline_s=2.0) as z:
        z.wait_ready()
        before = served.counter("insight_requests_rejected_total", reason="too_large")
        big = _feat(np.zeros((300_000, 4), np.float32))
        with pytest.raises(ZenohCallError) as err:
            z.score(big)
        assert err.value.code == "RESOURCE_EXHAUSTED" and "message: expected at most" in err.value.message
        assert served.counter("insight_requests_rejected_total", reason="too_large") == before + 1
        raw = z._get("insight/bad-robot/score", b"\xff\xff\xff")
    reply = pb.ZenohReply.FromString(raw)
    assert reply.error.code == "INVALID_ARGUMENT" and "StepRequest" in reply.error.message


def _rejected(served, call, req, reason: str) -> tuple[str, str]:
    before = served.counter("insight_requests_rejected_total", reason=reason)
    with pytest.raises(grpc.RpcError) as err:
        call(req, timeout=1.0)
    assert served.counter("insight_requests_rejected_total", reason=reason) == before + 1
    return err.value.code().name, err.value.details()


def test_step_order_and_episodes(served):
    ep = uuid.uuid4().hex
    with HelpClient(served.address, deadline_s=1.0) as c:
        for i in (0, 1, 2):
            c.score(features_request(OK, "order-robot", ep, i))
        latest = c.decider.episodes.last("order-robot", ep)
        # index 1 with the state after index 2: a step of the past (a retry resends its old state)
        stale = features_request(OK, "order-robot", ep, 1)
        stale.episode_state = latest
        code, msg = _rejected(served, c.stub.ScoreStep, stale, "out_of_order")
        assert code == "FAILED_PRECONDITION" and "step_index: expected > 2" in msg
        # a later step without any state: never a silent fresh start
        code, msg = _rejected(served, c.stub.ScoreStep, features_request(OK, "order-robot", ep, 3),
                              "state_missing")
        assert code == "INVALID_ARGUMENT" and msg.startswith("episode_state: expected")
        # an EndEpisode without the last state
        code, msg = _rejected(served, c.stub.EndEpisode, pb.EndEpisodeRequest(
            robot_id="order-robot", episode_id="never-started", outcome=pb.OUTCOME_FAILURE), "state_missing")
        assert code == "INVALID_ARGUMENT" and msg.startswith("episode_state: expected")
        # an Outcome value this server does not know
        with pytest.raises(grpc.RpcError) as err:
            c.stub.EndEpisode(pb.EndEpisodeRequest(robot_id="order-robot", episode_id=ep, outcome=9,
                                                   episode_state=latest), timeout=1)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "outcome" in err.value.details()
        assert c.end_episode("order-robot", ep, "failure").episode.steps == 3  # nothing was lost


def test_still_serving_after_bad_inputs(served):
    """Runs after the tables above (file order): health SERVING and a good step scores."""
    with HelpClient(served.address, deadline_s=1.0) as c:
        health = health_pb2_grpc.HealthStub(c.channel)
        for name in ("", "insight.v1.HelpService"):
            resp = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=1)
            assert resp.status == health_pb2.HealthCheckResponse.SERVING
        reply = c.score(features_request(OK, "bad-robot", uuid.uuid4().hex, 0))
    assert 0.0 < reply.probability < 1.0
    assert served.counter("insight_requests_rejected_total", reason="invalid_argument") >= len(CASES)


def test_float_array_helper_declares_shape():
    arr = float_array(np.ones((2, 3)))
    assert list(arr.shape) == [2, 3] and arr.dtype == pb.DTYPE_FLOAT32 and len(arr.data) == 24
