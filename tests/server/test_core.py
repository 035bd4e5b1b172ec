"""The scoring core under load and failure, on real servers: micro-batching, the bounded queue,
deadlines, fail-safe, hot reload, graceful shutdown; the weak model's running pool."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import pytest
import torch
from grpc_health.v1 import health_pb2

from insight_cli.main import main
from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_core.checkpoint import META_FILE
from insight_core.models import pad_steps, pool_episode
from insight_core.scoring import Scorer
from insight_server.config import CoreConfig

from .conftest import make_steps, serve, write_checkpoint


class GatedScorer(Scorer):
    """The real model, held at a gate so tests can fill the queue deterministically
    (a harness for timing, not a mock: every logit is the real model's). The server's warm-up
    pass goes through before `armed` is set."""

    def __init__(self, inner: Scorer):
        super().__init__(inner.model, inner.meta, inner.version)
        self.gate = threading.Event()
        self.entered = threading.Event()
        self.armed = False
        self.batches: list[int] = []

    def step_logits(self, steps):
        if not self.armed:
            return super().step_logits(steps)
        self.entered.set()
        assert self.gate.wait(10)
        self.batches.append(len(steps))
        return super().step_logits(steps)


# The gated tests hold a step in the model thread and watch the server meanwhile; a lone step
# would otherwise be scored inline, holding the event loop itself at the gate, and keep-warm
# passes (which re-run the model on the latest step while it is idle) would pass the gate too
# and count as batches whenever the machine's timing lets one in.
MODEL_THREAD = CoreConfig(inline_gap_s=0.0, keep_warm_s=0.0)


class BrokenScorer(Scorer):
    """Stands in for a model that fails at run time, after a good warm-up (cannot be provoked
    with valid input)."""

    armed = False

    def step_logits(self, steps):
        if not self.armed:
            return super().step_logits(steps)
        raise RuntimeError("CUDA error: an illegal memory access (simulated)")


def _call_async(client: HelpClient, req: pb.StepRequest, out: list, timeout: float = 5.0):
    def run():
        try:
            out.append(client.stub.ScoreStep(req, timeout=timeout))
        except grpc.RpcError as e:
            out.append(e)
    t = threading.Thread(target=run)
    t.start()
    return t


def _wait_depth(s, depth: int) -> None:
    deadline = time.monotonic() + 5
    while s.registry.get_sample_value("insight_queue_depth") != depth:
        assert time.monotonic() < deadline, f"queue depth never reached {depth}"
        time.sleep(0.005)


def test_batching_overload_and_identical_logits(checkpoint):
    inner = Scorer.from_checkpoint(checkpoint)
    gated = GatedScorer(inner)
    # One token-count bucket (one batch); au within its bound of log(top_k).
    steps = [x for x in make_steps(40, seed=5, tokens=(20, 30)) if x[:, 0].max() < 3.0][:6]
    s = serve(gated, config=dataclasses.replace(MODEL_THREAD, max_queue=3, max_batch=16))
    gated.armed = True
    try:
        with HelpClient(s.address, deadline_s=1.0) as c:
            outs: list[list] = [[] for _ in range(4)]
            # step 0: nothing queued, model idle -> the model thread takes it at once (a batch
            # of one), held at the gate
            threads = [_call_async(c, features_request(steps[0], "b0", "e", 0), outs[0])]
            assert gated.entered.wait(5)
            _wait_depth(s, 0)
            # steps 1-3: the model is busy -> they fill the queue (3)
            threads += [_call_async(c, features_request(steps[i], f"b{i}", "e", 0), outs[i])
                        for i in (1, 2, 3)]
            _wait_depth(s, 3)
            with pytest.raises(grpc.RpcError) as err:  # queue full: refused at once
                c.score(features_request(steps[4], "b4", "e", 0))
            assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert s.counter("insight_requests_rejected_total", reason="overload") == 1
            gated.gate.set()
            for t in threads:
                t.join(10)
        assert gated.batches == [1, 3]  # the three queued steps went through in one batch
        got = [o[0].logit for o in outs]
        np.testing.assert_allclose(got, inner.step_logits(steps[:4]), atol=1e-5)
        assert s.registry.get_sample_value("insight_batch_size_sum") == 4
    finally:
        gated.gate.set()
        s.stop()


def test_deadline_exceeded_while_queued(checkpoint):
    gated = GatedScorer(Scorer.from_checkpoint(checkpoint))
    s = serve(gated, config=MODEL_THREAD)
    gated.armed = True
    try:
        with HelpClient(s.address, deadline_s=0.3) as c:
            held: list = []
            t = _call_async(c, features_request(make_steps(1)[0], "d0", "e", 0), held)
            assert gated.entered.wait(5)  # the model is busy with step d0
            with pytest.raises(grpc.RpcError) as err:  # queued behind it past its deadline
                c.score(features_request(make_steps(1)[0], "d1", "e", 0))
            assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
            deadline = time.monotonic() + 5  # the server gives up on its own at the same deadline
            while s.counter("insight_requests_rejected_total", reason="deadline") < 1:
                assert time.monotonic() < deadline
                time.sleep(0.02)
            gated.gate.set()
            t.join(5)
    finally:
        gated.gate.set()
        s.stop()


@pytest.mark.parametrize("fail_safe", [False, True])
def test_model_failure(checkpoint, fail_safe):
    inner = Scorer.from_checkpoint(checkpoint)
    broken = BrokenScorer(inner.model, inner.meta, inner.version)
    s = serve(broken, config=CoreConfig(fail_safe=fail_safe))
    broken.armed = True
    try:
        with HelpClient(s.address, deadline_s=1.0) as c:
            req = features_request(make_steps(1)[0], "f", uuid.uuid4().hex, 0)
            if fail_safe:
                r = c.score(req)
                assert r.help and r.reason == pb.REASON_FAIL_SAFE and np.isnan(r.logit)
                assert s.counter("insight_help_triggers_total", reason="fail_safe") == 1
            else:
                with pytest.raises(grpc.RpcError) as err:
                    c.score(req)
                assert err.value.code() == grpc.StatusCode.INTERNAL
                assert "CUDA" not in err.value.details() and "Traceback" not in err.value.details()
                assert s.counter("insight_requests_rejected_total", reason="internal") == 1
    finally:
        s.stop()


def test_hot_reload_good_then_bad(tmp_path, capsys):
    path = write_checkpoint(tmp_path / "ck", seed=1)
    s = serve(Scorer.from_checkpoint(path), path)
    step = make_steps(1)[0]
    try:
        with HelpClient(s.address, deadline_s=1.0) as c:
            v1 = c.model_info().version
            before = c.score(features_request(step, "h", "e1", 0)).logit
            write_checkpoint(path, seed=2)  # a new model in the same folder
            r = c.reload_model()
            assert r.reloaded and r.model_version != v1 and c.model_info().version == r.model_version
            after = c.score(features_request(step, "h", "e1", 1))
            assert after.model_version == r.model_version and after.logit != before
            meta = json.loads((path / META_FILE).read_text())
            meta["weights_sha256"] = "0" * 64  # the weights no longer match their metadata
            (path / META_FILE).write_text(json.dumps(meta))
            bad = c.reload_model()
            assert not bad.reloaded and bad.model_version == r.model_version and "SHA-256" in bad.error
            assert c.score(features_request(step, "h", "e1", 2)).model_version == r.model_version
        # the same through the command line: `insight client reload` exits 1 on a refused file
        assert main(["client", "reload", "--address", s.address]) == 1
        out = json.loads(capsys.readouterr().out)
        assert out["reloaded"] is False and out["model_version"] == r.model_version
        assert main(["client", "info", "--address", s.address]) == 0
        assert json.loads(capsys.readouterr().out)["version"] == r.model_version
        assert s.counter("insight_model_reloads_total", result="ok") == 1
        assert s.counter("insight_model_reloads_total", result="failure") == 2
        assert s.counter("insight_model_info", version=r.model_version, kind="strong") == 1
    finally:
        s.stop()


def test_graceful_shutdown_finishes_in_flight(checkpoint):
    gated = GatedScorer(Scorer.from_checkpoint(checkpoint))
    s = serve(gated, config=MODEL_THREAD)
    gated.armed = True
    c = HelpClient(s.address, deadline_s=1.0)
    try:
        out: list = []
        t = _call_async(c, features_request(make_steps(1)[0], "g", "e", 0), out)
        assert gated.entered.wait(5)
        stopper = threading.Thread(target=s.grpc.stop, args=(5.0, 1.0))
        stopper.start()
        deadline = time.monotonic() + 5
        while s.grpc.status("") != health_pb2.HealthCheckResponse.NOT_SERVING:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        with pytest.raises(grpc.RpcError) as err:  # new work is refused while draining
            c.score(features_request(make_steps(1)[0], "g2", "e", 0))
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
        time.sleep(1.2)  # past the drain time: server.stop(grace) has closed the listener
        gated.gate.set()
        t.join(5)
        stopper.join(10)
        assert isinstance(out[0], pb.StepReply)  # the in-flight call finished normally
    finally:
        gated.gate.set()
        c.close()
        s.core.close()


def test_a_stop_without_the_announcement_still_finishes_in_flight(checkpoint):
    """What SIGINT does (`Sidecar.stop(announce=False)`: no NOT_SERVING window): the listener
    closes at once, yet the step the server had accepted is answered, not cut off."""
    gated = GatedScorer(Scorer.from_checkpoint(checkpoint))
    s = serve(gated, config=MODEL_THREAD)
    gated.armed = True
    try:
        with HelpClient(s.address, deadline_s=1.0) as c, ThreadPoolExecutor(2) as pool:
            step = features_request(make_steps(1)[0], "g", "e", 0)
            reply = pool.submit(c.stub.ScoreStep, step, timeout=5.0)
            assert gated.entered.wait(5)
            stopped = pool.submit(s.grpc.stop, 5.0, 0.0)
            time.sleep(0.3)
            assert not stopped.done()  # the stop waits on the held step, inside its grace
            gated.gate.set()
            assert isinstance(reply.result(5), pb.StepReply)  # the in-flight call finished normally
            stopped.result(10)
    finally:
        gated.gate.set()
        s.core.close()


def test_weak_model_running_pool_matches_episode_forward(tmp_path):
    path = write_checkpoint(tmp_path / "weak", seed=3, kind="weak")
    scorer = Scorer.from_checkpoint(path)
    steps = make_steps(7, seed=9)
    s = serve(scorer, path)
    try:
        with HelpClient(s.address, deadline_s=1.0) as c:
            replies = [c.score(features_request(x, "w", "ep", i)) for i, x in enumerate(steps)]
    finally:
        s.stop()
    x, mask = pad_steps(steps)  # (S, T, 4), (S, T)
    with torch.inference_mode():
        episode, step_logits = scorer.model(x[None], mask[None], torch.ones(1, len(steps), dtype=torch.bool))
    np.testing.assert_allclose([r.logit for r in replies], step_logits[0].numpy(), atol=1e-5)
    assert replies[-1].episode.pooled_logit == pytest.approx(float(episode[0]), abs=1e-5)
    pooled_2 = pool_episode(step_logits[:, :2].double(), torch.ones(1, 2, dtype=torch.bool),
                            scorer.meta.model)
    assert replies[1].episode.pooled_logit == pytest.approx(float(pooled_2[0]), abs=1e-5)


def test_per_robot_labels_are_capped():
    from prometheus_client import CollectorRegistry

    from insight_server.prometheus import OTHER_ROBOTS, Metrics

    registry = CollectorRegistry()
    m = Metrics(registry, robot_label_cap=2)
    for robot, help_ in (("r1", True), ("r2", False), ("r3", True), ("r4", True), ("r1", False)):
        m.count_robot_step(robot, help_)
    value = registry.get_sample_value
    assert value("insight_robot_steps_scored_total", {"robot": "r1"}) == 2
    assert value("insight_robot_steps_scored_total", {"robot": OTHER_ROBOTS}) == 2
    assert value("insight_robot_steps_scored_total", {"robot": "r3"}) is None
    assert value("insight_robot_help_triggers_total", {"robot": "r1"}) == 1
    assert value("insight_robot_help_triggers_total", {"robot": "r2"}) is None  # never asked
    assert value("insight_robot_help_triggers_total", {"robot": OTHER_ROBOTS}) == 2
    off = Metrics(CollectorRegistry())
    assert off.robot_steps is None and off.robot_help is None  # off unless opted in


def test_steps_outside_the_models_token_range_are_scored_and_counted(tmp_path):
    """A model card's token_range is what the model has seen: a shorter or longer step is still
    answered by the model, and counted by reason so an operator sees the mismatch."""
    from insight_core.checkpoint import CheckpointMeta, Provenance, save_checkpoint
    from insight_core.models import ModelConfig, build_model

    torch.manual_seed(0)
    config = ModelConfig(kind="strong")
    path = save_checkpoint(tmp_path / "ranged", build_model(config).eval(),
                           CheckpointMeta(config, provenance=Provenance(token_range=(10, 20))))
    s = serve(Scorer.from_checkpoint(path), path)
    try:
        with HelpClient(s.address, deadline_s=5.0) as c:
            replies = [c.score(features_request(make_steps(1, seed=n, tokens=(n, n + 1))[0], "r", "e", i))
                       for i, n in enumerate((4, 10, 15, 20, 21, 40))]
        assert [r.reason for r in replies] == [pb.REASON_MODEL] * 6
        assert s.counter("insight_out_of_range_steps_total", reason="fewer_tokens") == 1
        assert s.counter("insight_out_of_range_steps_total", reason="more_tokens") == 2
        assert s.counter("insight_steps_scored_total", transport="grpc") == 6
    finally:
        s.stop()


def test_model_info_says_which_runtime_serves(tmp_path):
    """GetModelInfo names the forward this process runs (the container test checks `compiled`)."""
    path = write_checkpoint(tmp_path / "ck", seed=1)
    scorer = Scorer.from_checkpoint(path, runtime="eager")
    s = serve(scorer, path)
    try:
        with HelpClient(s.address, deadline_s=5.0) as c:
            info = c.model_info()
        assert info.runtime == scorer.runtime.name == "eager"
        assert info.version == scorer.version
    finally:
        s.stop()
