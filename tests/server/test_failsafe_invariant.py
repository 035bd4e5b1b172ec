"""The fail-safe invariant (docs/security.md): a reply says help=False only when a finite score
was computed from in-contract inputs and fell below the threshold.

Everything runs against a real in-process scoring core (the wire decoding the transports share,
the real batcher and model). A model that really returns -inf (its last layer's weights set to
-3e38, finite values that `load_state` accepts) stands in for a model gone numerically wrong.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from prometheus_client import CollectorRegistry

from insight_client.decision import from_reply
from insight_client.payload import features_request, top_k_only_request, top_k_request
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_core.checkpoint import Threshold
from insight_core.contract import DEFAULT_CONTRACT
from insight_core.errors import InsightError
from insight_core.features import LOGP_FLOOR, MAX_ABS_LOGIT, feature_bounds, validate_features
from insight_core.scoring import Scorer
from insight_server import wire
from insight_server.config import CoreConfig
from insight_server.errors import classify
from insight_server.model_holder import ModelHolder
from insight_server.prometheus import Metrics
from insight_server.service import ScoringCore

from .conftest import make_steps, write_checkpoint


class Core:
    """A scoring core on its own registry; `step(req)` is what every transport does with a request."""

    def __init__(self, scorer: Scorer, **config: object):
        self.registry = CollectorRegistry()
        metrics = Metrics(self.registry)
        self.core = ScoringCore(ModelHolder(scorer, None, metrics), metrics, CoreConfig(**config))

    def step(self, req: pb.StepRequest) -> pb.StepReply:
        return wire.reply_to_proto(self.core.score_step(wire.step_from_proto(req), "test",
                                                        time.perf_counter(), 5.0))

    def value(self, name: str, **labels: str) -> float:
        return self.registry.get_sample_value(name, labels) or 0.0

    def close(self) -> None:
        self.core.close()


@pytest.fixture(scope="module")
def scorer(tmp_path_factory) -> Scorer:
    return Scorer.from_checkpoint(write_checkpoint(tmp_path_factory.mktemp("fs") / "m", 0,
                                                   steps=make_steps(12)))


@pytest.fixture(scope="module")
def broken(tmp_path_factory) -> Scorer:
    """A real model whose logit is -inf for every ordinary step (sigmoid 0: "all is well")."""
    s = Scorer.from_checkpoint(write_checkpoint(tmp_path_factory.mktemp("fs") / "b", 0))
    with torch.no_grad():
        s.model.head[2].weight.fill_(-3e38)
        s.model.head[2].bias.zero_()
    assert np.isneginf(s.step_logits(make_steps(3))).all()
    return s


@pytest.fixture(scope="module")
def core(scorer):
    c = Core(scorer)
    yield c
    c.close()


def test_threshold_never_reads_non_finite_as_no_help():
    for t in (Threshold(0.5), Threshold(0.5, "logit")):
        assert t.decide([math.nan, -math.inf, math.inf]).all()
        assert not t.decide([-30.0]).any()


@pytest.mark.parametrize("fail_safe", [True, False])
def test_non_finite_model_score_is_fail_safe_or_refused_and_counted(broken, fail_safe):
    c = Core(broken, fail_safe=fail_safe)
    try:
        req = features_request(make_steps(1)[0], "r1", "e1", 0)
        if fail_safe:
            reply = c.step(req)
            assert reply.help and reply.reason == pb.REASON_FAIL_SAFE and math.isnan(reply.probability)
        else:
            with pytest.raises(Exception) as info:
                c.step(req)
            f = c.core.failure(info.value)
            assert (f.code, f.reason) == ("INTERNAL", "non_finite")
            assert c.value("insight_requests_rejected_total", reason="non_finite") == 1
        assert c.value("insight_non_finite_scores_total") == 1
    finally:
        c.close()


def test_client_never_proceeds_on_a_non_finite_reply():
    for p, z in ((math.nan, math.nan), (0.0, -math.inf), (math.nan, 0.0)):
        reply = pb.StepReply(robot_id="r", episode_id="e", probability=p, logit=z, help=False,
                             reason=pb.REASON_MODEL)
        d = from_reply(reply, 0.0)
        assert d.help and d.fail_safe and not d.scored and "finite" in d.error


# The fail-open payloads: finite but huge features or logits.
HUGE = [
    ("au", features_request(np.tile([[1e20, 0.5, 1.0, -0.5]], (8, 1)), "r", "e", 0), "au"),
    ("entropy", features_request(np.tile([[0.5, 0.5, 1e20, -0.5]], (8, 1)), "r", "e", 0), "entropy"),
    ("logp", features_request(np.tile([[0.5, 0.5, 1.0, -1e20]], (8, 1)), "r", "e", 0), "logp"),
    ("chosen_logit", top_k_only_request(np.tile(np.linspace(5, 0, 30), (9, 1)), "r", "e", 0,
                                        chosen_logit=np.full(9, -1e20)), "chosen_logit"),
    ("top_k", top_k_only_request(np.tile(np.linspace(1e20, 0, 30), (9, 1)), "r", "e", 0), "top_k_logits"),
    ("log_normalizer", top_k_request(np.tile(np.linspace(5, 0, 30), (9, 1)), np.full(9, 1e20),
                                     np.full(9, 1.0), "r", "e", 0), "log_normalizer"),
]


@pytest.mark.parametrize(("what", "req", "field"), HUGE, ids=[h[0] for h in HUGE])
def test_huge_inputs_are_refused_naming_the_field(core, what, req, field):
    with pytest.raises(InsightError) as info:
        core.step(req)
    assert field in info.value.field and "expected" in str(info.value)
    assert classify(info.value).code == "INVALID_ARGUMENT"


def test_bounds_are_the_definitions():
    b = feature_bounds(DEFAULT_CONTRACT)
    assert b.au_max == b.entropy_max == pytest.approx(math.log(2**24)) and b.logp_min == LOGP_FLOOR
    assert feature_bounds(DEFAULT_CONTRACT.replace(entropy_vocab="top_k")).entropy_max == pytest.approx(
        math.log(30))
    # The edges themselves are in contract.
    validate_features(np.array([[b.au_max, 1.0, b.entropy_max, b.logp_min]]), DEFAULT_CONTRACT)


def test_extreme_in_contract_inputs_score_finite(core):
    """The corners of the bounds box and the largest logits give a finite score with this model."""
    b = feature_bounds(DEFAULT_CONTRACT)
    corners = np.array([[a, e, h, p] for a in (0, b.au_max) for e in (1e-6, 1.0)
                        for h in (0, b.entropy_max) for p in (0, b.logp_min)], np.float32)
    reply = core.step(features_request(corners, "corner", "e", 0))
    assert math.isfinite(reply.logit)
    z = np.full((9, 30), -MAX_ABS_LOGIT)
    z[:, 0] = MAX_ABS_LOGIT
    reply = core.step(top_k_only_request(z, "corner", "e2", 0, chosen_logit=np.full(9, -MAX_ABS_LOGIT)))
    assert math.isfinite(reply.logit)


_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.sampled_from([0.0, -0.0, 1e-45, 1e4, -1e4, 1e20, -1e20, 3e38, -3e38]),
    st.floats(-50, 50, width=32),
)


@st.composite
def payloads(draw) -> pb.StepRequest:
    form = draw(st.sampled_from(["features", "top_k", "top_k_only"]))
    t = draw(st.integers(1, 12))
    if form == "features":
        arr = np.array(draw(st.lists(_VALUES, min_size=4 * t, max_size=4 * t)), np.float32).reshape(t, 4)
        return features_request(arr, "prop", "e", 0)
    k = 30
    z = -np.sort(-np.array(draw(st.lists(_VALUES, min_size=t * k, max_size=t * k)),
                           np.float32).reshape(t, k), axis=1)
    chosen = draw(st.one_of(st.none(), st.lists(_VALUES, min_size=t, max_size=t)))
    if form == "top_k_only":
        return top_k_only_request(z, "prop", "e", 0, chosen_logit=chosen)
    lse = draw(st.lists(_VALUES, min_size=t, max_size=t))
    ent = draw(st.lists(_VALUES, min_size=t, max_size=t))
    return top_k_request(z, lse, ent, "prop", "e", 0, chosen_logit=chosen)


def _check_invariant(c: Core, req: pb.StepRequest, episode: int) -> None:
    req.episode_id = f"e{episode}"
    try:
        reply = c.step(req)
    except Exception as e:  # a refusal: classified, never INTERNAL except a non-finite score
        f = classify(e)
        assert f.code != "INTERNAL" or f.reason == "non_finite", f
        assert len(f.message) <= 512
        return
    finite = math.isfinite(reply.probability) and math.isfinite(reply.logit)
    assert reply.help or finite, reply
    assert reply.help or reply.reason == pb.REASON_MODEL
    assert from_reply(reply, 0.0).help or finite


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(req=payloads(), n=st.integers(0, 10**9))
def test_no_reply_is_ok_with_help_false_and_a_non_finite_score(core, req, n):
    _check_invariant(core, req, n)


@pytest.fixture(scope="module")
def broken_cores(broken):
    cores = {fs: Core(broken, fail_safe=fs) for fs in (True, False)}
    yield cores
    for c in cores.values():
        c.close()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(req=payloads(), n=st.integers(0, 10**9), fail_safe=st.booleans())
def test_invariant_holds_for_a_model_gone_wrong(broken_cores, req, n, fail_safe):
    _check_invariant(broken_cores[fail_safe], req, n)


def test_offline_score_cli_never_says_no_help_for_a_non_finite_score(tmp_path, capsys):
    """`insight score` with a real checkpoint whose finite weights drive every logit to -inf."""
    import json

    from insight_cli.main import main
    from insight_core.checkpoint import CheckpointMeta, save_checkpoint
    from insight_core.models import ModelConfig, build_model

    torch.manual_seed(0)
    model = build_model(ModelConfig()).eval()
    with torch.no_grad():
        model.head[2].weight.fill_(-3e38)
        model.head[2].bias.zero_()
    path = save_checkpoint(tmp_path / "gone-wrong", model, CheckpointMeta(ModelConfig()))
    np.savez(tmp_path / "steps.npz", **{f"s{i}": s for i, s in enumerate(make_steps(4, seed=5))})
    assert main(["score", "--model", str(path), "--features", str(tmp_path / "steps.npz")]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) == 4 and all(r["help"] and not math.isfinite(r["logit"]) for r in rows)
