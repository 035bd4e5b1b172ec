"""Real servers on loopback give the same decisions as offline `insight score` for the same steps,
over gRPC unary, gRPC stream, Zenoh query and Zenoh pub/sub, and through `insight client score`."""

from __future__ import annotations

import json
import queue
import uuid

import numpy as np
import pytest

from insight_cli.main import main
from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request, top_k_only_request, top_k_request
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.zenoh_client import ZenohHelpClient, unwrap
from insight_core.contract import DEFAULT_CONTRACT
from insight_core.features import features_from_topk


@pytest.fixture(scope="module")
def offline(checkpoint, steps_npz) -> list[dict]:
    """What `insight score` prints for the steps, one dict per step."""
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["score", "--model", str(checkpoint), "--features", str(steps_npz)]) == 0
    return [json.loads(line) for line in out.getvalue().splitlines()]


def _check_same(offline: list[dict], replies: list[pb.StepReply]) -> None:
    assert len(replies) == len(offline)
    helps = [r.help for r in replies]
    assert helps == [o["help"] for o in offline]
    assert 0 < sum(helps) < len(helps)  # the median threshold gives both decisions
    np.testing.assert_allclose([r.logit for r in replies], [o["logit"] for o in offline], rtol=0, atol=1e-5)
    assert {r.model_version for r in replies} == {offline[0]["model_version"]}
    assert all(r.reason == pb.REASON_MODEL for r in replies)


def _requests(steps, episode: str) -> list[pb.StepRequest]:
    return [features_request(s, "robot-1", episode, i) for i, s in enumerate(steps)]


def test_grpc_unary_matches_offline(served, steps, offline):
    with HelpClient(served.address, deadline_s=1.0) as c:
        replies = [c.score(r) for r in _requests(steps, "unary")]
    _check_same(offline, replies)
    last = replies[-1].episode
    assert last.steps == len(steps) and last.flags == sum(o["help"] for o in offline)
    first = next(i for i, o in enumerate(offline) if o["help"])
    assert last.first_help_step == first


def test_grpc_stream_matches_offline(served, steps, offline):
    with HelpClient(served.address, deadline_s=1.0) as c:
        replies = list(c.stream(_requests(steps, "stream"), timeout_s=10))
    _check_same(offline, replies)
    assert [r.step_index for r in replies] == list(range(len(steps)))


def test_grpc_stream_without_deadline(served, steps):
    """A long-lived stream carries no deadline: each step still waits at most request_timeout_s."""
    with HelpClient(served.address, deadline_s=1.0) as c:
        replies = list(c.stream(_requests(steps[:3], "stream-no-deadline")))
    assert [r.step_index for r in replies] == [0, 1, 2]


def test_zenoh_query_matches_offline(served, steps, offline):
    with ZenohHelpClient(served.zenoh_endpoint, deadline_s=2.0) as z:
        z.wait_ready()
        replies = [z.score(r) for r in _requests(steps, "zquery")]
    _check_same(offline, replies)


def test_zenoh_pubsub_matches_offline(served, steps, offline):
    with ZenohHelpClient(served.zenoh_endpoint, deadline_s=2.0) as z:
        z.wait_ready()
        inbox = z.replies("robot-1")
        replies = []
        for r in _requests(steps, "zpubsub"):
            for _ in range(5):  # a subscriber declared just now may miss the first answer:
                z.publish(r)  # publishing the same step again is an idempotent retry
                try:
                    replies.append(unwrap(inbox.get(timeout=1.0)))
                    break
                except queue.Empty:
                    continue
    _check_same(offline, replies)


@pytest.mark.parametrize("transport", ["grpc", "stream", "zenoh"])
def test_client_cli_matches_offline(served, steps_npz, offline, transport, capsys):
    address = served.zenoh_endpoint if transport == "zenoh" else served.address
    rc = main(["client", "score", "--address", address, "--features", str(steps_npz),
               "--transport", transport, "--episode-id", f"cli-{transport}"])
    assert rc == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["help"] for x in lines] == [o["help"] for o in offline]
    assert [x["step"] for x in lines] == list(range(len(offline)))
    assert {x["reason"] for x in lines} == {"model"}
    np.testing.assert_allclose([x["probability"] for x in lines], [o["probability"] for o in offline],
                               atol=1e-6)


def test_top_k_forms_match_core_features(served, checkpoint):
    """Raw top-K payloads are trimmed and featurised by the server exactly as insight_core does."""
    from insight_core.scoring import Scorer

    rng = np.random.default_rng(3)
    t_raw, k = 25, 40
    logits = -np.sort(-rng.normal(2.0, 2.0, (t_raw, k)), axis=1).astype(np.float32)
    lse = (logits.max(1) + np.log(np.exp(logits - logits.max(1, keepdims=True)).sum(1)) + 0.7)
    ent = rng.uniform(0.5, 3.0, t_raw).astype(np.float32)
    scorer = Scorer.from_checkpoint(checkpoint)
    exact = features_from_topk(logits, DEFAULT_CONTRACT, lse.astype(np.float32), ent)
    approx = features_from_topk(logits, DEFAULT_CONTRACT)
    expected = scorer.step_logits([exact.values, approx.values])
    ep = uuid.uuid4().hex
    with HelpClient(served.address, deadline_s=1.0) as c:
        r1 = c.score(top_k_request(logits, lse, ent, "robot-2", ep, 0))
        r2 = c.score(top_k_only_request(logits, "robot-2", ep, 1))
    assert not r1.approximate and r2.approximate
    np.testing.assert_allclose([r1.logit, r2.logit], expected, atol=1e-5)


def test_decode_failure_asks_for_help(served, steps):
    with HelpClient(served.address, deadline_s=1.0) as c:
        r = c.score(features_request(steps[0], "robot-3", "decode", 0, decode_failed=True))
    assert r.help and r.reason == pb.REASON_DECODE_FAILURE
    assert served.counter("insight_help_triggers_total", reason="decode_failure") >= 1


def test_retry_returns_the_same_answer(served, steps):
    with HelpClient(served.address, deadline_s=1.0) as c:
        first = c.score(features_request(steps[1], "robot-4", "retry", 0))
        again = c.score(features_request(steps[1], "robot-4", "retry", 0))
    assert (again.logit, again.help, again.episode.steps) == (first.logit, first.help, 1)
    assert again.episode_state == first.episode_state  # answered afresh, identically


def test_reflection_lists_the_services(served):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    with HelpClient(served.address, deadline_s=1.0) as c:
        stub = reflection_pb2_grpc.ServerReflectionStub(c.channel)
        req = reflection_pb2.ServerReflectionRequest(list_services="")
        resp = next(iter(stub.ServerReflectionInfo(iter([req]), timeout=2)))
    names = {s.name for s in resp.list_services_response.service}
    assert {"insight.v1.HelpService", "insight.v1.AdminService", "grpc.health.v1.Health"} <= names


def test_start_episode_and_model_info(served):
    with HelpClient(served.address, deadline_s=1.0) as c:
        started = c.start_episode("robot-5", "explicit", "open the drawer")
        info = c.model_info()
        summary = c.end_episode("robot-5", "explicit", "success")
    assert started.episode.steps == 0 and started.model_version == info.version
    assert info.kind == "strong" and info.contract.top_k == 30 and info.contract.head_trim == 3
    assert info.threshold_applies_to == pb.THRESHOLD_SPACE_LOGIT
    assert summary.outcome == pb.OUTCOME_SUCCESS and summary.episode.steps == 0
