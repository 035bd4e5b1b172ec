"""Robot-side fail-safes counted fleet-wide: a client's own fail-safe (and refused) decisions ride
on its next request (`StepRequest.client_fail_safes`) and the sidecar counts them, once it accepts
that step, as insight_client_fail_safes_total{reason}. Against a real in-process sidecar whose
scoring core is gated: held past the client's deadline (DEADLINE_EXCEEDED) or overloaded
(RESOURCE_EXHAUSTED); either way the sidecar never accepts the gated step."""

from __future__ import annotations

import asyncio
import uuid

import grpc
import pytest

from insight_client.decision import (
    CLIENT_FAIL_SAFE_CAUSES,
    MAX_CLIENT_FAIL_SAFE_COUNT,
    ClientFailSafes,
)
from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_core.scoring import Scorer
from insight_server.errors import Overloaded
from tests.server.conftest import serve

METRIC = "insight_client_fail_safes_total"


@pytest.fixture(scope="module")
def gated(checkpoint):
    """A served sidecar and a gate: None lets steps through, "slow" holds them past any client
    deadline used here, "overloaded" refuses them at once as a full queue."""
    s = serve(Scorer.from_checkpoint(checkpoint), checkpoint)
    real = s.core.score_step_async
    gate: dict[str, str | None] = {"mode": None}

    async def gated_score(step, *args, **kwargs):
        if gate["mode"] == "slow":
            await asyncio.sleep(2.0)  # cancelled when the client's deadline passes: never counted
            raise Overloaded("queue: gated")
        if gate["mode"] == "overloaded":
            raise Overloaded("queue: expected room, got a gated sidecar")
        return await real(step, *args, **kwargs)

    s.core.score_step_async = gated_score
    try:
        yield s, gate
    finally:
        s.stop()


def _counts(s) -> dict[str, float]:
    return {c: s.counter(METRIC, reason=c) for c in CLIENT_FAIL_SAFE_CAUSES}


def _delta(before: dict, after: dict) -> dict:
    return {c: after[c] - before[c] for c in after if after[c] != before[c]}


def _req(steps, episode: str, index: int = 0):
    return features_request(steps[index], "robot-fs", episode, index)


def test_fail_safes_then_success_counts_exactly_those_in_between(gated, steps):
    s, gate = gated
    before = _counts(s)
    with HelpClient(s.address, deadline_s=0.2) as c:
        episode = uuid.uuid4().hex[:10]
        gate["mode"] = "slow"
        for _ in range(2):
            d = c.decide(_req(steps, episode))
            assert d.fail_safe and d.error.startswith("DEADLINE_EXCEEDED"), d.error
        gate["mode"] = "overloaded"
        d = c.decide(_req(steps, episode))
        assert d.fail_safe and d.error.startswith("RESOURCE_EXHAUSTED"), d.error
        # in the robot's own process, by cause; the sidecar has heard of none yet
        assert c.decider.fail_safes == {"DEADLINE_EXCEEDED": 2, "RESOURCE_EXHAUSTED": 1}
        assert c.decider.reports.pending == {"DEADLINE_EXCEEDED": 2, "RESOURCE_EXHAUSTED": 1}
        assert _delta(before, _counts(s)) == {}

        gate["mode"] = None
        d = c.decide(_req(steps, episode))
        assert d.scored and d.source == "sidecar"
        assert _delta(before, _counts(s)) == {"DEADLINE_EXCEEDED": 2, "RESOURCE_EXHAUSTED": 1}
        # cleared once accepted: the next accepted step reports nothing again
        assert not c.decider.reports.pending
        assert c.decide(_req(steps, episode, 1)).scored
        assert _delta(before, _counts(s)) == {"DEADLINE_EXCEEDED": 2, "RESOURCE_EXHAUSTED": 1}
        assert c.decider.fail_safes == {"DEADLINE_EXCEEDED": 2, "RESOURCE_EXHAUSTED": 1}  # the tally stays


def test_counts_are_kept_after_a_refusal_and_the_refusal_is_reported(gated, steps):
    s, gate = gated
    gate["mode"] = None
    before = _counts(s)
    with HelpClient(s.address, deadline_s=0.2) as c:
        gate["mode"] = "overloaded"
        assert c.decide(_req(steps, uuid.uuid4().hex[:10])).fail_safe
        gate["mode"] = None
        # step 1 of an episode nobody started, without its state: refused (its report not counted)
        refused = c.decide(_req(steps, uuid.uuid4().hex[:10], 1))
        assert refused.reason == "rejected", refused
        code = refused.error.split(":", 1)[0]
        assert c.decider.rejections.total == 1
        assert c.decider.reports.pending == {"RESOURCE_EXHAUSTED": 1, code: 1}
        assert _delta(before, _counts(s)) == {}
        assert c.decide(_req(steps, uuid.uuid4().hex[:10])).scored
        assert _delta(before, _counts(s)) == {"RESOURCE_EXHAUSTED": 1, code: 1}
        assert c.decider.fail_safes == {"RESOURCE_EXHAUSTED": 1}  # refusals are in `rejections`


def test_a_bad_report_is_refused_naming_the_field_and_unknown_causes_are_other(gated, steps):
    s, gate = gated
    gate["mode"] = None
    before = _counts(s)
    with HelpClient(s.address, deadline_s=2.0) as c:
        bad = _req(steps, uuid.uuid4().hex[:10])
        bad.client_fail_safes.add(cause="UNAVAILABLE", count=1)
        bad.client_fail_safes.add(cause="UNAVAILABLE", count=MAX_CLIENT_FAIL_SAFE_COUNT + 1)
        with pytest.raises(grpc.RpcError) as e:
            c.stub.ScoreStep(bad, timeout=2.0)  # the raw stub: the SDK would replace the field
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert e.value.details().startswith("client_fail_safes[1].count: expected at most 1000000")
        many = _req(steps, uuid.uuid4().hex[:10])
        for _ in range(33):
            many.client_fail_safes.add(cause="UNAVAILABLE", count=1)
        with pytest.raises(grpc.RpcError) as e:
            c.stub.ScoreStep(many, timeout=2.0)
        assert e.value.details().startswith("client_fail_safes: expected at most 32 entries")
        assert _delta(before, _counts(s)) == {}

        odd = _req(steps, uuid.uuid4().hex[:10])
        odd.client_fail_safes.add(cause="made-up-cause", count=3)
        odd.client_fail_safes.add(cause="UNAVAILABLE", count=MAX_CLIENT_FAIL_SAFE_COUNT)
        c.stub.ScoreStep(odd, timeout=2.0)
        assert _delta(before, _counts(s)) == {"other": 3, "UNAVAILABLE": MAX_CLIENT_FAIL_SAFE_COUNT}
        assert "made-up-cause" not in str([m.samples for m in s.registry.collect()])


def test_backlog_is_sent_in_capped_chunks_and_restored_when_not_accepted():
    r = ClientFailSafes()
    for _ in range(3):
        r.note("DEADLINE_EXCEEDED", fail_safe=True)
    r.note("INVALID_ARGUMENT", fail_safe=False)
    r.note("SOMETHING_NEW", fail_safe=True)
    assert r.counts == {"DEADLINE_EXCEEDED": 3, "other": 1} and r.total == 4
    req = pb.StepRequest()
    r.attach(req)
    assert {e.cause: e.count for e in req.client_fail_safes} == {
        "DEADLINE_EXCEEDED": 3, "INVALID_ARGUMENT": 1, "other": 1}
    assert not r.pending  # in flight: a concurrent request carries none of them
    other = pb.StepRequest()
    r.attach(other)
    assert not other.client_fail_safes
    r.restore(req)  # not accepted: back for the next request
    assert r.pending == {"DEADLINE_EXCEEDED": 3, "INVALID_ARGUMENT": 1, "other": 1}
    assert not req.client_fail_safes
    r.pending["UNAVAILABLE"] = MAX_CLIENT_FAIL_SAFE_COUNT + 5
    r.attach(req)
    assert {e.cause: e.count for e in req.client_fail_safes}["UNAVAILABLE"] == MAX_CLIENT_FAIL_SAFE_COUNT
    assert r.pending == {"UNAVAILABLE": 5}
