"""HelpClient / AsyncHelpClient fail-safe behaviour against real sidecars that are down, slow
(a real `insight serve` frozen with SIGSTOP: it accepts TCP but answers nothing) and overloaded
(`--max-queue 1 --max-batch 1` flooded). Every call must come back within its deadline plus a
generous margin for this noisy 2-core machine (a behaviour check, not a performance target)."""

from __future__ import annotations

import asyncio
import threading
import time
import uuid

import grpc
import numpy as np
import pytest

from insight_client.aio_client import AsyncHelpClient
from insight_client.decision import DEFAULT_DEADLINE_S, HelpDecision, RequestRejected
from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_fleet.process import spawn_sidecar
from tests.client.conftest import free_port, stopped
from tests.server.conftest import make_steps

# Scheduling slack on this loaded 2-core machine (other jobs, the demo's subprocesses): a call that
# ignored its deadline would hang for as long as the sidecar is frozen, far beyond this.
MARGIN_S = 1.0


def _req(step: np.ndarray, robot: str = "r", index: int = 0, decode_failed: bool = False):
    return features_request(step, robot, uuid.uuid4().hex[:10], index, decode_failed=decode_failed)


def _assert_fail_safe(d: HelpDecision, code: str | tuple[str, ...], help_: bool, deadline_s: float) -> None:
    assert not d.scored and d.reason == "fail_safe" and d.source == "client" and d.fail_safe
    assert d.help is help_
    assert d.probability is None and d.logit is None and d.model_version == "" and d.reply is None
    assert d.error.startswith(code), d.error
    assert d.latency_s < deadline_s + MARGIN_S, (d.latency_s, deadline_s)


def _timed(fn, *args):
    start = time.monotonic()
    out = fn(*args)
    return out, time.monotonic() - start


def test_default_deadline_is_sized_for_a_control_loop():
    assert 0 < DEFAULT_DEADLINE_S <= 0.1  # within one 10 Hz control period
    with HelpClient("127.0.0.1:1") as c:
        assert c.deadline_s == DEFAULT_DEADLINE_S and c.fail_safe == "ask_for_help"
    with pytest.raises(ValueError, match="fail_safe: expected one of"):
        HelpClient("127.0.0.1:1", fail_safe="ignore")
    with pytest.raises(ValueError, match="deadline_s: expected a positive"):
        HelpClient("127.0.0.1:1", deadline_s=0)


@pytest.mark.parametrize("policy, help_", [("ask_for_help", True), ("proceed", False)])
def test_sidecar_down_unary_stream_async(steps, policy, help_):
    address = f"127.0.0.1:{free_port()}"  # nothing listens there
    deadline = 0.2
    with HelpClient(address, deadline_s=deadline, fail_safe=policy) as c:
        for _ in range(3):  # first call and retries on a failed channel alike
            d, wall = _timed(c.decide, _req(steps[0]))
            _assert_fail_safe(d, "UNAVAILABLE", help_, deadline)
            assert wall < deadline + MARGIN_S
        # a decode failure known on the robot asks for help whatever the policy
        assert c.decide(_req(steps[0], decode_failed=True)).help is True
        with c.open_stream() as s:
            d, wall = _timed(s.decide, _req(steps[1]))
            _assert_fail_safe(d, "UNAVAILABLE", help_, deadline)
            assert wall < deadline + MARGIN_S

    async def run() -> list[HelpDecision]:
        async with AsyncHelpClient(address, deadline_s=deadline, fail_safe=policy) as ac:
            return [await ac.decide(_req(steps[0])), await ac.open_stream().decide(_req(steps[1]))]

    for d in asyncio.run(run()):
        _assert_fail_safe(d, "UNAVAILABLE", help_, deadline)


def test_healthy_sidecar_scores_and_rejections_raise(sidecar, steps):
    proc, _ = sidecar
    with HelpClient(proc.grpc_address, deadline_s=2.0) as c:
        c.wait_ready(10)
        req = _req(steps[2], robot="healthy")
        d = c.decide(req)
        raw = c.score(req)  # the same step again, with the state it was first sent with: the same reply
        assert d.scored and d.source == "sidecar" and d.reason == "model" and not d.error
        assert d.help == raw.help and d.probability == pytest.approx(raw.probability)
        assert d.model_version == raw.model_version != ""
        with c.open_stream() as s:
            ep = uuid.uuid4().hex
            got = [s.decide(features_request(x, "healthy-stream", ep, i)) for i, x in enumerate(steps)]
            assert s.opened == 1 and [g.step_index for g in got] == list(range(len(steps)))
            assert all(g.scored for g in got) and {g.help for g in got} == {True, False}
        bad = features_request(np.full((5, 4), np.nan, np.float32), "healthy", "bad", 0)
        refused = c.decide(bad)  # a refusal is help, never proceed, and never an exception
        assert (refused.help, refused.scored) == (True, False)
        assert (refused.reason, refused.source) == ("rejected", "sidecar")
        assert refused.error.startswith("INVALID_ARGUMENT: features.values: expected no NaN")
        assert c.decider.rejections.counts[("INVALID_ARGUMENT", "features.values")] == 1
        c.decide(bad)
        assert c.decider.rejections.total == 2  # counted every time, logged once per cause
        with c.open_stream() as stream:  # the stream's refusal: help too
            assert stream.decide(bad).reason == "rejected"
    strict = HelpClient(proc.grpc_address, deadline_s=5.0, strict=True)  # development: raise
    with strict, pytest.raises(RequestRejected, match="INVALID_ARGUMENT: features.values: expected no NaN"):
        strict.decide(bad)


def test_healthy_sidecar_asyncio_unary_and_stream(sidecar, steps):
    proc, _ = sidecar

    async def run() -> tuple[list[HelpDecision], int]:
        async with AsyncHelpClient(proc.grpc_address, deadline_s=5.0) as ac:
            unary = [await ac.decide(_req(steps[0], robot="aio"))]
            stream = ac.open_stream()
            ep = uuid.uuid4().hex
            got = [await stream.decide(features_request(x, "aio-stream", ep, i)) for i, x in enumerate(steps)]
            stream.close()
            bad = features_request(np.full((5, 4), np.nan, np.float32), "aio", "bad", 0)
            refused = [await ac.decide(bad), await ac.open_stream().decide(bad)]
            assert all(d.help and d.reason == "rejected" and d.error.startswith("INVALID_ARGUMENT")
                       for d in refused)
            assert ac.decider.rejections.total == 2
            async with AsyncHelpClient(proc.grpc_address, deadline_s=5.0, strict=True) as strict:
                with pytest.raises(RequestRejected, match="INVALID_ARGUMENT"):
                    await strict.decide(bad)
            return unary + got, stream.opened

    got, opened = asyncio.run(run())
    assert opened == 1 and all(d.scored and d.source == "sidecar" for d in got)
    assert [d.step_index for d in got[1:]] == list(range(len(steps)))
    with HelpClient(proc.grpc_address, deadline_s=5.0) as c:  # the same answers as the sync client
        sync = [c.decide(features_request(x, "sync-stream", "e", i)).probability for i, x in enumerate(steps)]
    assert [d.probability for d in got[1:]] == pytest.approx(sync, abs=1e-6)


def test_slow_sidecar_deadline_exceeded_then_recovers(sidecar, steps):
    proc, _ = sidecar
    deadline = 0.15
    with HelpClient(proc.grpc_address, deadline_s=deadline) as c, c.open_stream(deadline_s=2.0) as s:
        assert c.decide(_req(steps[3]), deadline_s=5.0).scored  # connected and warm
        ep = uuid.uuid4().hex
        assert s.decide(features_request(steps[3], "slow-stream", ep, 0)).scored
        with stopped(proc):
            for i in range(3):
                d, wall = _timed(c.decide, _req(steps[4]))
                _assert_fail_safe(d, "DEADLINE_EXCEEDED", True, deadline)
                assert wall < deadline + MARGIN_S
                d, wall = _timed(s.decide, features_request(steps[4], "slow-stream", ep, i + 1), deadline)
                _assert_fail_safe(d, "DEADLINE_EXCEEDED", True, deadline)
                assert wall < deadline + MARGIN_S

            async def run() -> list[HelpDecision]:
                async with AsyncHelpClient(proc.grpc_address, deadline_s=deadline) as ac:
                    return [await ac.decide(_req(steps[4])),
                            await ac.open_stream().decide(_req(steps[5]))]

            for d in asyncio.run(run()):  # a fresh channel never gets the server's HTTP/2 SETTINGS
                _assert_fail_safe(d, ("DEADLINE_EXCEEDED", "UNAVAILABLE"), True, deadline)
        # continued: the same client answers again; the stream reopens after its timeouts
        assert _eventually(lambda: c.decide(_req(steps[5]), deadline_s=2.0).scored)
        assert s.decide(features_request(steps[5], "slow-stream", ep, 10)).scored and s.opened >= 2


def _eventually(probe, within_s: float = 15.0) -> bool:
    end = time.monotonic() + within_s
    while time.monotonic() < end:
        if probe():
            return True
        time.sleep(0.1)
    return False


@pytest.mark.slow
def test_overloaded_sidecar_resource_exhausted(checkpoint):
    """A flood of 256-token steps at a sidecar that queues one step: refusals become fail-safes."""
    flood = make_steps(24, seed=9, tokens=(250, 256))
    deadline = 2.0
    with spawn_sidecar(checkpoint, "--max-queue", "1", "--max-batch", "1") as proc, \
            HelpClient(proc.grpc_address, deadline_s=deadline, fail_safe="proceed") as c:
        c.wait_ready(10)
        seen: list[HelpDecision] = []
        for _ in range(5):  # rounds until the queue overflowed at least once
            barrier = threading.Barrier(len(flood))
            out: list[HelpDecision | None] = [None] * len(flood)

            def call(i: int, barrier: threading.Barrier, out: list) -> None:
                barrier.wait()
                out[i] = c.decide(_req(flood[i], robot=f"flood-{i}"))

            threads = [threading.Thread(target=call, args=(i, barrier, out)) for i in range(len(flood))]
            for t in threads:
                t.start()
            for t in threads:
                t.join(deadline + 10)
            seen += [d for d in out if d is not None]
            if any(d.error.startswith("RESOURCE_EXHAUSTED") for d in seen):
                break
    refused = [d for d in seen if d.fail_safe]
    assert any(d.error.startswith("RESOURCE_EXHAUSTED: queue") for d in refused), [d.error for d in seen]
    for d in refused:
        _assert_fail_safe(d, "RESOURCE_EXHAUSTED", False, deadline)  # "proceed" chosen explicitly
    assert any(d.scored for d in seen)  # the sidecar kept answering the steps it took
    assert all(d.latency_s < deadline + MARGIN_S for d in seen)


@pytest.mark.slow
def test_reconnects_after_sidecar_restart(checkpoint, steps):
    port = free_port()
    address = f"127.0.0.1:{port}"
    quick_stop = ("--drain-s", "0", "--grace-s", "0.5")
    with HelpClient(address, deadline_s=2.0, reconnect_max_s=0.5) as c:
        with spawn_sidecar(checkpoint, "--grpc-address", address, *quick_stop):
            assert c.decide(_req(steps[6])).scored
        d = c.decide(_req(steps[6]), deadline_s=0.2)
        _assert_fail_safe(d, "UNAVAILABLE", True, 0.2)
        with spawn_sidecar(checkpoint, "--grpc-address", address, *quick_stop):
            assert _eventually(lambda: c.decide(_req(steps[7]), deadline_s=0.5).scored)


def test_rpc_layer_still_raises(sidecar, steps):
    """The plain RPCs keep grpc's contract (the server tests and tools rely on it)."""
    with HelpClient(f"127.0.0.1:{free_port()}", deadline_s=0.2) as c, pytest.raises(grpc.RpcError) as e:
        c.score(_req(steps[0]))
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE


@pytest.mark.parametrize("policy, help_", [("ask_for_help", True), ("proceed", False)])
def test_decide_steps_fail_safe_per_step(sidecar, steps, policy, help_):
    """ScoreSteps: nothing listening or a frozen sidecar makes every step of the call the
    fail-safe's (counted once per step, its report kept for the next call); a healthy one answers
    every robot's step and carries each episode's state, sync and asyncio alike."""
    proc, _ = sidecar
    n, deadline = 5, 0.2
    with HelpClient(f"127.0.0.1:{free_port()}", deadline_s=deadline, fail_safe=policy) as c:
        got, wall = _timed(c.decide_steps, [_req(steps[i], robot=f"down-{i}") for i in range(n)])
        assert len(got) == n and wall < deadline + MARGIN_S
        for d in got:
            _assert_fail_safe(d, "UNAVAILABLE", help_, deadline)
        assert c.decider.fail_safes["UNAVAILABLE"] == n == c.decider.reports.pending["UNAVAILABLE"]
    with HelpClient(proc.grpc_address, deadline_s=deadline, fail_safe=policy) as c:
        episodes = [uuid.uuid4().hex for _ in range(n)]

        def batch(index: int) -> list:
            return [features_request(steps[(index + i) % len(steps)], f"batch-{i}", episodes[i], index)
                    for i in range(n)]

        first = c.decide_steps(batch(0), deadline_s=5.0)  # connected and warm
        assert all(d.scored and d.reply.episode.steps == 1 for d in first)
        with stopped(proc):
            got, wall = _timed(c.decide_steps, batch(1))
        assert wall < deadline + MARGIN_S
        for d in got:
            _assert_fail_safe(d, "DEADLINE_EXCEEDED", help_, deadline)
        assert c.decider.fail_safes["DEADLINE_EXCEEDED"] == n
        # answered again: each robot's step 1 carries the state of its step 0 (the timed-out call
        # left it), and the first request reports the fail-safes
        again = _eventually_steps(c, batch)
        assert all(d.scored and d.reply.episode.steps == 2 for d in again)
        assert not c.decider.reports.pending

    async def run() -> list[HelpDecision]:
        async with AsyncHelpClient(proc.grpc_address, deadline_s=5.0) as ac:
            return await ac.decide_steps([_req(steps[i], robot=f"aio-batch-{i}") for i in range(n)])

    assert all(d.scored and d.source == "sidecar" for d in asyncio.run(run()))


def _eventually_steps(c: HelpClient, batch) -> list[HelpDecision]:
    """decide_steps of step 1 until the resumed sidecar answers every step (first calls may still
    meet the reconnecting channel)."""
    end = time.monotonic() + 15.0
    while True:
        got = c.decide_steps(batch(1), deadline_s=2.0)
        if all(d.scored for d in got) or time.monotonic() > end:
            return got
        time.sleep(0.1)
