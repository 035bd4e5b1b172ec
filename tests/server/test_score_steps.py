"""ScoreSteps, the batch RPC, on real servers: each step answered exactly as ScoreStep answers
it, a bad step refused on its own (counted once, with the unary reason), the fail-safe per step,
the bounds (steps per call, queue room, message size), an empty call, two steps of one episode,
and the clients' decide_steps carrying every robot's episode state."""

from __future__ import annotations

import dataclasses
import uuid

import grpc
import numpy as np
import pytest

from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_core.scoring import Scorer
from insight_server.config import MAX_STEPS_PER_CALL, CoreConfig

from .conftest import make_steps, serve
from .test_bad_inputs import CASES, OK
from .test_core import MODEL_THREAD, BrokenScorer

ROBOTS = 8


def _rejected(served, reason: str) -> float:
    return served.counter("insight_requests_rejected_total", reason=reason)


def _call(client: HelpClient, requests: list[pb.StepRequest], timeout: float = 10.0) -> list:
    """The raw ScoreSteps results (no episode state carried: the requests as given)."""
    return list(client.stub.ScoreSteps(pb.ScoreStepsRequest(steps=requests), timeout=timeout).results)


@pytest.mark.parametrize("max_batch", [1, 16])
def test_batch_answers_each_step_as_the_unary_rpc(checkpoint, max_batch):
    """Same robots, episodes and steps, one client per RPC (each keeps its own states): the
    replies are equal field for field, episode_state bytes included, step after step, except the
    score: two float32 forward passes of the same step may differ in the last bits, batched (a
    padded batch against a batch-1 pass, as unary steps that meet in a batch do) and even at
    --max-batch 1 (the kernel a pass gets depends on its thread and its buffers' alignment: 7e-9
    apart once in a full CI run), so the logit is compared to 1e-5."""
    s = serve(Scorer.from_checkpoint(checkpoint), config=CoreConfig(max_batch=max_batch))
    steps = make_steps(ROBOTS * 3, seed=11)
    episodes = [uuid.uuid4().hex for _ in range(ROBOTS)]
    try:
        with HelpClient(s.address, deadline_s=10.0) as unary, HelpClient(s.address, deadline_s=10.0) as batch:
            for index in range(3):
                requests = [features_request(steps[index * ROBOTS + r], f"batch-{r}", episodes[r], index)
                            for r in range(ROBOTS)]
                one_by_one = [unary.score(pb.StepRequest.FromString(q.SerializeToString()))
                              for q in requests]
                decisions = batch.decide_steps(requests, deadline_s=10.0)
                for d, u in zip(decisions, one_by_one, strict=True):
                    assert d.scored and d.reason == "model" and d.source == "sidecar"
                    got = d.reply
                    assert (got.robot_id, got.episode_id, got.step_index) == (u.robot_id, u.episode_id,
                                                                              index)
                    assert got.logit == pytest.approx(u.logit, abs=1e-5)
                    assert got.probability == pytest.approx(u.probability, abs=1e-5)
                    assert got.help == u.help
                    assert got.episode_state == u.episode_state and got.episode == u.episode
                    assert got.episode.steps == index + 1
                    assert (got.model_version, got.threshold, got.reason) == (u.model_version, u.threshold,
                                                                              u.reason)
        assert s.counter("insight_steps_scored_total", transport="grpc_batch") == 3 * ROBOTS
        assert s.counter("insight_steps_scored_total", transport="grpc") == 3 * ROBOTS
    finally:
        s.stop()


def _good(n: int, tag: str) -> list[pb.StepRequest]:
    return [features_request(x, f"{tag}-{i}", uuid.uuid4().hex, 0) for i, x in enumerate(make_steps(n, 2))]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_one_bad_step_is_refused_and_the_others_answered(served, case):
    _, bad, code, text, reason = case
    requests = _good(2, "around") + [bad] + _good(2, "after")
    before, scored = _rejected(served, reason), served.counter("insight_steps_scored_total",
                                                                transport="grpc_batch")
    with HelpClient(served.address) as c:
        results = _call(c, requests)
    assert [r.WhichOneof("result") for r in results] == ["reply", "reply", "error", "reply", "reply"]
    err = results[2].error
    assert (err.code, err.reason) == (code, reason) and text in err.message, err
    assert "Traceback" not in err.message
    assert _rejected(served, reason) == before + 1  # counted once, as the unary refusal is
    assert served.counter("insight_steps_scored_total", transport="grpc_batch") == scored + 4
    for q, r in zip(requests, results, strict=True):
        if r.WhichOneof("result") == "reply":
            assert (r.reply.robot_id, r.reply.step_index) == (q.robot_id, q.step_index)


def test_episode_state_refusals_per_step(served):
    """A missing state, a stale one (out of order) and a forged one each refuse only their step."""
    ep = uuid.uuid4().hex
    with HelpClient(served.address, deadline_s=10.0) as c:
        first = c.score(features_request(OK, "state-r", ep, 0))
        second = c.score(features_request(OK, "state-r", ep, 1))
        stale = features_request(OK, "state-r", ep, 1)
        stale.episode_state = second.episode_state  # step 1 again after the state of step 1
        forged = features_request(OK, "state-f", ep, 1)
        forged.episode_state = bytes([first.episode_state[0] ^ 1]) + first.episode_state[1:]
        requests = [features_request(OK, "state-m", ep, 3), stale, forged, *_good(1, "state-ok")]
        want = [("INVALID_ARGUMENT", "state_missing"), ("FAILED_PRECONDITION", "out_of_order"),
                ("INVALID_ARGUMENT", None), None]
        before = {r: _rejected(served, r) for r in ("state_missing", "out_of_order")}
        results = _call(c, requests)
    for r, w in zip(results, want, strict=True):
        if w is None:
            assert r.WhichOneof("result") == "reply"
            continue
        assert r.error.code == w[0] and (w[1] is None or r.error.reason == w[1])
        assert r.error.message.startswith(("episode_state:", "step_index:")), r.error.message
    assert all(_rejected(served, r) == before[r] + 1 for r in before)


def test_two_steps_of_one_episode_in_one_call(served):
    """The first is scored; the second names steps[i] (its state would be the first's input, not
    its reply's); another robot's step in the same call is answered."""
    ep = uuid.uuid4().hex
    requests = [features_request(OK, "twice", ep, 0), features_request(OK, "other", ep, 0),
                features_request(OK, "twice", ep, 1)]
    before = _rejected(served, "invalid_argument")
    with HelpClient(served.address) as c:
        results = _call(c, requests)
        assert [r.WhichOneof("result") for r in results] == ["reply", "reply", "error"]
        assert results[2].error.code == "INVALID_ARGUMENT" and results[2].error.reason == "invalid_argument"
        assert results[2].error.message.startswith("steps[2]: expected at most one step per robot and "
                                                   "episode in a call"), results[2].error.message
        assert "steps[0]" in results[2].error.message
        assert _rejected(served, "invalid_argument") == before + 1
        # the same episode's next step in the next call, with the first reply's state, is scored
        again = features_request(OK, "twice", ep, 1)
        again.episode_state = results[0].reply.episode_state
        (next_,) = _call(c, [again])
        assert next_.reply.episode.steps == 2


def test_empty_call_answers_nothing(served):
    scored = served.counter("insight_steps_scored_total", transport="grpc_batch")
    rejected = sum(_rejected(served, r) for r in ("invalid_argument", "malformed"))
    with HelpClient(served.address) as c:
        assert _call(c, []) == []
        assert c.decide_steps([]) == [] and c.score_steps([]) == []
    assert served.counter("insight_steps_scored_total", transport="grpc_batch") == scored
    assert sum(_rejected(served, r) for r in ("invalid_argument", "malformed")) == rejected


def test_steps_per_call_bound(served):
    requests = [features_request(OK, f"many-{i}", "e", 0) for i in range(MAX_STEPS_PER_CALL + 1)]
    before = _rejected(served, "invalid_argument")
    with HelpClient(served.address, deadline_s=10.0) as c:
        with pytest.raises(grpc.RpcError) as err:
            c.score_steps(requests)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert err.value.details() == (f"steps: expected at most {MAX_STEPS_PER_CALL} steps per call, "
                                       f"got {MAX_STEPS_PER_CALL + 1} steps")
        assert _rejected(served, "invalid_argument") == before + 1  # the call, once
        decisions = c.decide_steps(requests)  # every step refused: help, never proceed
        assert {(d.help, d.scored, d.reason) for d in decisions} == {(True, False, "rejected")}
        assert len(decisions) == MAX_STEPS_PER_CALL + 1
        assert len(_call(c, requests[:MAX_STEPS_PER_CALL])) == MAX_STEPS_PER_CALL  # at the bound: served


def test_message_size_limit_applies_to_the_whole_call(served):
    big = features_request(np.zeros((300_000, 4), np.float32), "big", "e", 0)  # 4.8 MB
    with HelpClient(served.address, max_message_bytes=16 << 20, deadline_s=30.0) as c:
        decisions = c.decide_steps([*_good(2, "small"), big])
    assert all(d.fail_safe and d.error.startswith("RESOURCE_EXHAUSTED") for d in decisions)
    assert c.decider.fail_safes["RESOURCE_EXHAUSTED"] == 3  # counted per step


def test_undecodable_call(served):
    before = _rejected(served, "malformed")
    with grpc.insecure_channel(served.address) as channel:
        call = channel.unary_unary("/insight.v1.HelpService/ScoreSteps")
        with pytest.raises(grpc.RpcError) as err:
            call(b"\xff\xff\xff", timeout=5.0)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "insight.v1.ScoreStepsRequest" in err.value.details()
    assert _rejected(served, "malformed") == before + 1


def test_steps_beyond_the_queue_room_are_overloaded(checkpoint):
    """The call's steps are queued together under one lock: the queue's room takes the first
    ones, the rest are refused at once (RESOURCE_EXHAUSTED, overload), as unary steps would be."""
    s = serve(Scorer.from_checkpoint(checkpoint), config=dataclasses.replace(MODEL_THREAD, max_queue=4))
    try:
        with HelpClient(s.address, deadline_s=10.0) as c:
            decisions = c.decide_steps(_good(6, "room"))
        assert [d.reason for d in decisions] == ["model"] * 4 + ["fail_safe"] * 2
        assert all(d.error.startswith("RESOURCE_EXHAUSTED: queue: expected fewer than 4")
                   for d in decisions[4:])
        assert s.counter("insight_requests_rejected_total", reason="overload") == 2
    finally:
        s.stop()


@pytest.mark.parametrize("fail_safe", [True, False])
def test_model_failure_per_step(checkpoint, fail_safe):
    """With the sidecar's fail-safe every step of the call is help (reason fail_safe, no
    probability), even for a client whose own policy is proceed; without it every step is
    INTERNAL, counted per step, and the client's fail-safe decides each."""
    inner = Scorer.from_checkpoint(checkpoint)
    broken = BrokenScorer(inner.model, inner.meta, inner.version)
    s = serve(broken, config=CoreConfig(fail_safe=fail_safe))
    broken.armed = True
    policy = "proceed" if fail_safe else "ask_for_help"
    try:
        with HelpClient(s.address, deadline_s=10.0, fail_safe=policy) as c:
            requests = _good(5, "broken")
            raw = _call(c, [pb.StepRequest.FromString(q.SerializeToString()) for q in requests])
            decisions = c.decide_steps(requests)
        assert len(decisions) == 5 and all(d.help and not d.scored and d.fail_safe for d in decisions)
        if fail_safe:
            assert all(r.reply.help and r.reply.reason == pb.REASON_FAIL_SAFE and np.isnan(r.reply.logit)
                       for r in raw)
            assert {d.source for d in decisions} == {"sidecar"}
            assert s.counter("insight_help_triggers_total", reason="fail_safe") == 10
            assert s.counter("insight_requests_rejected_total", reason="internal") == 0
        else:
            assert {(r.error.code, r.error.reason) for r in raw} == {("INTERNAL", "internal")}
            assert all("Traceback" not in r.error.message and "CUDA" not in r.error.message for r in raw)
            assert {d.source for d in decisions} == {"client"}
            assert c.decider.fail_safes["INTERNAL"] == 5
            assert s.counter("insight_requests_rejected_total", reason="internal") == 10
    finally:
        s.stop()


def test_draining_refuses_the_whole_call_once(checkpoint):
    s = serve(Scorer.from_checkpoint(checkpoint))
    try:
        s.core.drain()
        with HelpClient(s.address, deadline_s=10.0) as c:
            with pytest.raises(grpc.RpcError) as err:
                c.score_steps(_good(3, "drain"))
            assert err.value.code() == grpc.StatusCode.UNAVAILABLE
            assert err.value.details().startswith("server: expected to be serving, got draining")
            assert s.counter("insight_requests_rejected_total", reason="shutting_down") == 1
            assert not c.decider.episodes  # nothing kept: the steps were not answered
    finally:
        s.stop()
