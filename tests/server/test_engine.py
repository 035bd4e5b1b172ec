"""Serving engine v2 on real servers: idle streams and channels cost no worker, the batcher is
robot-fair and buckets by token count, a cancelled step is counted, and the multi-process
sidecar (`--workers 2`) refuses a held port, reloads every worker before the RPC returns, drains
on SIGTERM under load without losing an accepted step, exits at once on a second signal, and
answers each Zenoh message exactly once."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import grpc
import grpc.aio
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc
from insight_core.scoring import Scorer
from insight_fleet.process import spawn_sidecar
from insight_server.batcher import MicroBatcher, Ready
from insight_server.errors import Overloaded
from insight_server.prometheus import Metrics

from .conftest import free_port, serve, write_checkpoint

PROMPT_S = 5.0  # "promptly": a generous bound for a loaded 2-core CI machine, not a latency target


def _step(seed: int = 0, tokens: int = 24) -> np.ndarray:
    """A valid (T, 4) feature step (au < log 30, eu in (0, 1], entropy small, logp <= 0)."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0.0, 2.0, tokens), rng.uniform(0.05, 1.0, tokens),
                     rng.uniform(0.0, 2.0, tokens), -rng.uniform(0.0, 3.0, tokens)],
                    axis=1).astype(np.float32)


def _health(address: str, timeout: float) -> int:
    with grpc.insecure_channel(address) as ch:
        return health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=timeout).status


def test_idle_streams_and_channels_do_not_block_health_or_scoring(checkpoint):
    s = serve(Scorer.from_checkpoint(checkpoint), checkpoint)

    async def hold_idle() -> None:
        streams = [grpc.aio.insecure_channel(s.address) for _ in range(10)]
        unary = [grpc.aio.insecure_channel(s.address) for _ in range(1000)]
        calls = []
        try:
            for ch in streams:  # 10 connections x 100 open StreamSteps calls that send nothing
                stub = pb_grpc.HelpServiceStub(ch)
                calls += [stub.StreamSteps() for _ in range(100)]
            await asyncio.gather(*(ch.channel_ready() for ch in streams + unary))
            await asyncio.sleep(0.5)  # the server has seen every call open
            t0 = time.monotonic()
            status = await asyncio.to_thread(_health, s.address, PROMPT_S)
            with HelpClient(s.address, deadline_s=PROMPT_S) as c:
                reply = await asyncio.to_thread(c.score, features_request(_step(), "busy", "e", 0))
            assert status == health_pb2.HealthCheckResponse.SERVING
            assert reply.model_version == s.core.models.current.version
            assert time.monotonic() - t0 < 2 * PROMPT_S
        finally:
            for call in calls:
                call.cancel()
            await asyncio.gather(*(ch.close() for ch in streams + unary))

    try:
        asyncio.run(hold_idle())
    finally:
        s.stop()


def test_batcher_is_fair_per_robot_and_buckets_by_tokens(checkpoint):
    from prometheus_client import CollectorRegistry

    scorer = Scorer.from_checkpoint(checkpoint)
    b = MicroBatcher(Metrics(CollectorRegistry()), max_batch=4, max_queue=16, max_per_robot=3)
    with b._cv:  # the model thread cannot take a batch meanwhile (the condition's lock is reentrant)
        far = time.monotonic() + 30
        flood = [b.submit(scorer, Ready(_step(i)), far, "flooder") for i in range(3)]
        with pytest.raises(Overloaded, match="flooder"):  # its own lane is full ...
            b.submit(scorer, Ready(_step(9)), far, "flooder")
        others = [b.submit(scorer, Ready(_step(10 + i)), far, f"r{i}") for i in range(3)]  # ... not the queue
        long_ = b.submit(scorer, Ready(_step(20, tokens=60)), far, "long")  # another token bucket
        first = b._take()
    assert [i.robot for i in first] == ["flooder", "r0", "r1", "r2"]  # one per robot in turn
    assert all(abs(i.work.tokens - 24) <= 16 for i in first)  # the 60-token step waits
    for item in first:
        item.future.set_result(0.0)
    for fut in (*flood[1:], *others, long_):
        assert np.isfinite(fut.result(timeout=PROMPT_S))  # the rest is scored when the model frees
    b.stop()


class _Watched(Scorer):
    """The real model, noting which thread ran each forward pass."""

    def __init__(self, inner: Scorer):
        super().__init__(inner.model, inner.meta, inner.version)
        self.threads: list[str] = []

    def step_logits(self, steps):
        self.threads.append(threading.current_thread().name)
        return super().step_logits(steps)


def test_a_lone_step_runs_on_the_loop_and_a_crowd_on_the_model_thread(checkpoint):
    from prometheus_client import CollectorRegistry

    scorer = _Watched(Scorer.from_checkpoint(checkpoint))
    b = MicroBatcher(Metrics(CollectorRegistry()), inline_gap_s=60.0)  # later steps: never lone

    async def run() -> str:
        far = time.monotonic() + 30
        await b.score_async(scorer, Ready(_step(0)), far, "r0")  # the first: lone, the model idle
        await asyncio.gather(*(b.score_async(scorer, Ready(_step(i)), far, f"r{i}") for i in range(1, 5)))
        return threading.current_thread().name

    try:
        loop_thread = asyncio.run(run())
    finally:
        b.stop()
    assert scorer.threads[0] == loop_thread
    assert scorer.threads[1:] and set(scorer.threads[1:]) == {"insight-batcher"}


class _Slow(_Watched):
    """The real model behind a 50 ms pause: a model, or a CPU, slower than the inline gap."""

    def step_logits(self, steps):
        time.sleep(0.05)
        return super().step_logits(steps)


def test_steps_that_waited_behind_an_inline_pass_are_batched_not_inline(checkpoint):
    """An inline pass longer than the gap must not make the steps queued behind it look lone:
    they go to the model thread; after a real pause, a step runs inline again."""
    from prometheus_client import CollectorRegistry

    scorer = _Slow(Scorer.from_checkpoint(checkpoint))
    b = MicroBatcher(Metrics(CollectorRegistry()), inline_gap_s=0.01)

    async def run() -> str:
        far = time.monotonic() + 30
        await asyncio.gather(*(b.score_async(scorer, Ready(_step(i)), far, f"r{i}") for i in range(3)))
        await asyncio.sleep(0.2)  # a pause longer than the gap: the next step is lone again
        await b.score_async(scorer, Ready(_step(3)), far, "r3")
        return threading.current_thread().name

    try:
        loop_thread = asyncio.run(run())
    finally:
        b.stop()
    # the first step inline; the two that waited behind it on the model thread; then inline again
    assert scorer.threads[0] == loop_thread and scorer.threads[-1] == loop_thread, scorer.threads
    assert set(scorer.threads[1:-1]) == {"insight-batcher"}, scorer.threads


def test_keep_warm_reruns_the_idle_model_uncounted_and_stops(checkpoint):
    from prometheus_client import CollectorRegistry

    from insight_server.batcher import KEEP_WARM_FOR_S

    registry = CollectorRegistry()
    scorer = _Watched(Scorer.from_checkpoint(checkpoint))
    b = MicroBatcher(Metrics(registry), keep_warm_s=0.01)
    try:
        assert np.isfinite(b.score(scorer, Ready(_step(0)), time.monotonic() + 30, "r0"))
        time.sleep(KEEP_WARM_FOR_S + 1.0)  # warm passes ran, then stopped
        passes = len(scorer.threads)
        time.sleep(1.0)
        assert len(scorer.threads) == passes  # none after KEEP_WARM_FOR_S
    finally:
        b.stop()
    assert passes > 2  # the real step and warm passes on the model thread
    assert set(scorer.threads[1:]) == {"insight-batcher"}
    assert registry.get_sample_value("insight_model_duration_seconds_count") == 1  # warm ones uncounted


def test_cancelled_step_is_counted_as_deadline(checkpoint):
    from .test_core import MODEL_THREAD, GatedScorer

    gated = GatedScorer(Scorer.from_checkpoint(checkpoint))
    s = serve(gated, config=MODEL_THREAD)
    gated.armed = True
    try:
        with HelpClient(s.address, deadline_s=5.0) as c:
            held = c.stub.ScoreStep.future(features_request(_step(1), "c0", "e", 0))
            assert gated.entered.wait(5)  # the model is busy with c0
            queued = c.stub.ScoreStep.future(features_request(_step(2), "c1", "e", 0), timeout=5)
            time.sleep(0.3)  # c1 is queued on the server
            queued.cancel()  # the client gives up
            end = time.monotonic() + PROMPT_S
            while s.counter("insight_requests_rejected_total", reason="deadline") < 1:
                assert time.monotonic() < end, "a cancelled step left no trace in the metrics"
                time.sleep(0.02)
            gated.gate.set()
            assert held.result(timeout=5).step_index == 0
    finally:
        gated.gate.set()
        s.stop()


def test_a_batch_with_one_bad_step_answers_the_others_and_refuses_that_one(checkpoint):
    """The features of a batch are computed (and checked) in one pass on the model thread: a step
    whose payload is refused there gets INVALID_ARGUMENT naming its field, and the rest of its
    batch is scored, with the logits each step gets alone."""
    from insight_client.payload import top_k_request

    from .test_core import MODEL_THREAD, GatedScorer

    rng = np.random.default_rng(5)
    payloads = []
    for _ in range(4):
        top = -np.sort(-rng.normal(0.0, 3.0, (40, 30)), axis=1).astype(np.float32)
        payloads.append((top, top[:, 0] + 2.0, np.full(40, 1.5, np.float32)))
    payloads[2][0][9, 3] = np.nan  # r2's step: refused by the features' checks
    gated = GatedScorer(Scorer.from_checkpoint(checkpoint))
    s = serve(gated, config=MODEL_THREAD)
    gated.armed = True
    try:
        with HelpClient(s.address, deadline_s=10.0) as c:
            held = c.stub.ScoreStep.future(features_request(_step(1), "c0", "e", 0))
            assert gated.entered.wait(5)  # the model is busy with c0
            queued = [c.stub.ScoreStep.future(top_k_request(*p, f"r{i}", "e", 0), timeout=10)
                      for i, p in enumerate(payloads)]
            end = time.monotonic() + PROMPT_S
            while s.core.batcher.waiting < 4:  # all four wait for the model: one batch
                assert time.monotonic() < end, "the steps did not reach the queue"
                time.sleep(0.01)
            gated.gate.set()
            assert held.result(timeout=10).step_index == 0
            with pytest.raises(grpc.RpcError) as err:
                queued[2].result(timeout=10)
            together = [queued[i].result(timeout=10).logit for i in (0, 1, 3)]
            alone = [c.stub.ScoreStep(top_k_request(*payloads[i], f"alone{i}", "e", 0), timeout=10).logit
                     for i in (0, 1, 3)]
    finally:
        gated.gate.set()
        s.stop()
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "top_k_logits" in err.value.details() and "NaN" in err.value.details(), err.value.details()
    assert gated.batches[:2] == [1, 3]  # c0, then the batch without the refused step
    assert together == pytest.approx(alone, abs=1e-5)
    assert s.counter("insight_requests_rejected_total", reason="invalid_argument") == 1


def test_malformed_request_is_invalid_argument_and_counted(served):
    with grpc.insecure_channel(served.address) as ch:
        raw = ch.unary_unary("/insight.v1.HelpService/ScoreStep")  # bytes in, bytes out
        with pytest.raises(grpc.RpcError) as err:
            raw(b"\xff\xff\xff\xff", timeout=5)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "insight.v1.StepRequest" in err.value.details() and "Traceback" not in err.value.details()
    assert served.counter("insight_requests_rejected_total", reason="malformed") >= 1


def _serve_cmd(model: Path, *flags: str) -> list[str]:
    return [sys.executable, "-m", "insight_cli.main", "serve", "--model", str(model), *flags]


@pytest.mark.slow
def test_a_held_port_refuses_to_start(checkpoint):
    with spawn_sidecar(checkpoint, "--workers", "2") as sidecar:
        for workers in ("2", "1"):
            done = subprocess.run(_serve_cmd(checkpoint, "--workers", workers, "--grpc-address",
                                             sidecar.grpc_address, "--metrics-address", "none",
                                             "--zenoh-endpoint", "none"),
                                  capture_output=True, text=True, timeout=60)
            assert done.returncode == 2
            lines = done.stderr.strip().splitlines()
            assert len(lines) == 1 and "grpc_address" in lines[0] and "in use" in lines[0], done.stderr


def _model_info_fresh(address: str) -> str:
    """GetModelInfo on a new connection (SO_REUSEPORT may hand it to any worker)."""
    with HelpClient(address, deadline_s=PROMPT_S) as c:
        return c.model_info().version


@pytest.mark.slow
def test_an_episode_over_many_connections_stays_whole_with_workers(checkpoint):
    """A policy server scores the steps, the robot ends the episode: different connections, so
    possibly different workers; the state each step carries keeps the episode whole."""
    with spawn_sidecar(checkpoint, "--workers", "2") as sidecar:
        for r in range(6):
            robot = f"many-{r}"
            with HelpClient(sidecar.grpc_address, deadline_s=PROMPT_S) as c:
                state = c.start_episode(robot, "e").episode_state
            logits = []
            for i in range(4):
                with HelpClient(sidecar.grpc_address, deadline_s=PROMPT_S) as c:  # a new connection each
                    req = features_request(_step(i), robot, "e", i)
                    req.episode_state = state
                    reply = c.score(req)
                    assert reply.episode.steps == i + 1
                    state, _ = reply.episode_state, logits.append(reply.logit)
            with HelpClient(sidecar.grpc_address, deadline_s=PROMPT_S) as c:
                assert c.end_episode(robot, "e", "success", episode_state=state).episode.steps == 4
        offline = Scorer.from_checkpoint(checkpoint).score([_step(i) for i in range(4)]).logits
        np.testing.assert_allclose(logits, offline, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_reload_reaches_every_worker_before_the_rpc_returns(tmp_path):
    model = write_checkpoint(tmp_path / "model", seed=21)
    with spawn_sidecar(model, "--workers", "2") as sidecar:
        old = _model_info_fresh(sidecar.grpc_address)
        write_checkpoint(model, seed=22)
        with HelpClient(sidecar.grpc_address, deadline_s=60) as c:
            r = c.reload_model()
        assert r.reloaded and r.model_version != old, r.error
        # Every worker logged its reload before the RPC returned; every connection sees it now.
        versions = {_model_info_fresh(sidecar.grpc_address) for _ in range(20)}
        assert versions == {r.model_version}
        end = time.monotonic() + PROMPT_S
        while sum(e.get("msg") == "model reloaded" for e in sidecar.log) < 2:
            assert time.monotonic() < end, "not every worker reloaded"
            time.sleep(0.05)


async def _robot(address: str, robot: str, steps: int, out: dict) -> None:
    """A control loop on one stream: step i+1 goes out after step i's reply."""
    async with grpc.aio.insecure_channel(address) as ch:
        call = pb_grpc.HelpServiceStub(ch).StreamSteps(timeout=60)
        state = b""
        try:
            for i in range(steps):
                req = features_request(_step(i), robot, "e", i)
                req.episode_state = state
                await call.write(req)
                out["sent"] += 1
                reply = await call.read()
                if reply is grpc.aio.EOF:
                    break
                out["replies"] += 1
                state = reply.episode_state
        except grpc.aio.AioRpcError as e:
            out["errors"][e.code().name] = out["errors"].get(e.code().name, 0) + 1
        except asyncio.InvalidStateError:  # the server ended the call between our write and read
            out["errors"]["ENDED"] = out["errors"].get("ENDED", 0) + 1


@pytest.mark.slow
def test_sigterm_under_load_drains_without_losing_an_accepted_step(checkpoint):
    with spawn_sidecar(checkpoint, "--workers", "2", "--drain-s", "0.5", "--grace-s", "5") as sidecar:
        out = {"sent": 0, "replies": 0, "errors": {}}

        async def fleet() -> None:
            robots = [asyncio.ensure_future(_robot(sidecar.grpc_address, f"t{r}", 100000, out))
                      for r in range(16)]
            while out["replies"] < 200:  # both workers are busy scoring
                await asyncio.sleep(0.05)
            sidecar.proc.send_signal(signal.SIGTERM)
            await asyncio.wait_for(asyncio.gather(*robots), timeout=60)

        asyncio.run(fleet())
        assert sidecar.proc.wait(timeout=30) == 0
    # Each robot's last step is either answered or refused as UNAVAILABLE (draining); a step the
    # server had accepted is never cut off.
    assert set(out["errors"]) <= {"UNAVAILABLE"}, out
    assert out["replies"] >= out["sent"] - 16 and out["replies"] > 200
    msgs = [e.get("msg") for e in sidecar.log]
    assert "sidecar draining" in msgs and "sidecar stopped" in msgs


@pytest.mark.slow
def test_a_second_signal_exits_at_once(checkpoint):
    with spawn_sidecar(checkpoint, "--workers", "2", "--drain-s", "60") as sidecar:
        sidecar.proc.send_signal(signal.SIGTERM)
        end = time.monotonic() + PROMPT_S
        while not any(e.get("msg") == "stop signal: draining" for e in sidecar.log):
            assert time.monotonic() < end
            time.sleep(0.02)
        sidecar.proc.send_signal(signal.SIGTERM)
        assert sidecar.proc.wait(timeout=PROMPT_S * 2) == 128 + signal.SIGTERM


def _scrape(port: int) -> dict[tuple[str, str], float]:
    from prometheus_client.parser import text_string_to_metric_families

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
        text = r.read().decode()
    return {(s.name, json.dumps(s.labels, sort_keys=True)): s.value
            for f in text_string_to_metric_families(text) for s in f.samples}


@pytest.mark.slow
def test_an_episode_started_over_grpc_scored_over_zenoh_and_ended_over_grpc_stays_whole(tmp_path,
                                                                                         checkpoint):
    """Each robot starts and ends its episode over its own gRPC connection (either worker) and
    sends its steps over Zenoh (worker 0): the state that travels keeps every episode whole."""
    pytest.importorskip("zenoh")
    from insight_client.zenoh_client import ZenohHelpClient

    token = "scoring-token-0123456789abcdef"
    (tmp_path / "token").write_text(token + "\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (spawn_sidecar(checkpoint, "--workers", "2", "--zenoh-endpoint", endpoint,
                        "--auth-token-file", str(tmp_path / "token")) as sidecar,
          ZenohHelpClient(endpoint, deadline_s=PROMPT_S) as z):
        z.wait_ready(PROMPT_S * 2)
        for r in range(8):  # both workers own some (all on one: p = 2 * 2**-8)
            robot = f"mixed-{r}"
            with HelpClient(sidecar.grpc_address, deadline_s=PROMPT_S, token=token) as c:  # a new connection
                c.start_episode(robot, "e")
                replies = [z.score(features_request(_step(i), robot, "e", i)) for i in range(3)]
                summary = c.end_episode(robot, "e", "failure", episode_state=replies[-1].episode_state)
            assert [rep.episode.steps for rep in replies] == [1, 2, 3]
            assert summary.episode.steps == 3


def test_zenoh_with_workers_scores_each_step_once(checkpoint):
    pytest.importorskip("zenoh")
    from insight_client.zenoh_client import ZenohHelpClient

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    n = 30
    with spawn_sidecar(checkpoint, "--workers", "2", "--zenoh-endpoint", endpoint) as sidecar:
        with ZenohHelpClient(endpoint, deadline_s=PROMPT_S) as z:
            z.wait_ready(PROMPT_S * 2)
            replies = [z.score(features_request(_step(i), "zq", "e", i)) for i in range(n)]
            published = z.replies("zp")
            answers = []
            for i in range(n):  # a control loop: the next step goes out with the last reply's state
                z.publish(features_request(_step(i), "zp", "e", i))
                answers.append(published.get(timeout=PROMPT_S))
            time.sleep(0.5)  # a second worker would have answered by now
            assert published.empty()
        assert [r.step_index for r in replies] == list(range(n))  # in order, none refused
        assert len(answers) == n
        m = _scrape(sidecar.metrics_port)
    scored = {json.loads(k[1]).get("transport"): v for k, v in m.items()
              if k[0] == "insight_steps_scored_total"}
    assert scored.get("zenoh_query") == n, scored  # one owner: each query scored exactly once
    assert scored.get("zenoh_pubsub") == n, scored  # and each published step
