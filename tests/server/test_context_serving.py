"""A model with context across steps, served: each step's episode_state carries its episode's
running means (`insight_core.context`), so a step scored over gRPC or Zenoh, by any sidecar that
holds the fleet's key, reads the same earlier steps as offline scoring of the whole episode,
whatever other episodes run beside it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_client.zenoh_client import ZenohHelpClient
from insight_core.checkpoint import CheckpointMeta, save_checkpoint
from insight_core.model_config import ModelConfig
from insight_core.research.synthetic import synthetic_dataset
from insight_core.research.train import train_model
from insight_core.research.train_config import TrainConfig
from insight_core.scoring import Scorer
from insight_server.episode_state import StateKeys

from .conftest import make_steps, serve


@pytest.fixture(scope="module")
def context_model(tmp_path_factory) -> Path:
    data = synthetic_dataset(10, seed=4, steps=(4, 7), tokens=(5, 12), prefix="x")
    model = ModelConfig(d_ff=64, context="previous")
    result = train_model(list(data.episodes), TrainConfig(max_epochs=1, patience=1, model=model),
                         progress=False)
    path = tmp_path_factory.mktemp("ctx") / "model"
    save_checkpoint(path, result.model, CheckpointMeta(model, data.contract, result.threshold))
    return path


def test_served_steps_read_their_own_episode_as_offline_scoring_does(context_model):
    scorer = Scorer.from_checkpoint(context_model)
    episodes = {"a": make_steps(6, seed=1), "b": make_steps(5, seed=2), "z": make_steps(4, seed=3)}
    offline = {e: scorer.score(steps).logits for e, steps in episodes.items()}
    # the context moves the scores: the same step scores differently after other steps
    assert not np.isclose(scorer.score(episodes["a"][1:2]).logits[0], offline["a"][1])
    served = serve(scorer, context_model, zenoh=True)
    try:
        got = {e: [] for e in episodes}
        with HelpClient(served.address, deadline_s=10.0) as c, \
                ZenohHelpClient(served.zenoh_endpoint, deadline_s=10.0) as z:
            for i in range(6):  # a and b interleaved over gRPC, z over Zenoh
                for e in ("a", "b", "z"):
                    if i < len(episodes[e]):
                        client = z if e == "z" else c
                        got[e].append(client.score(features_request(episodes[e][i], "r-" + e, e, i)).logit)
            # a retry sends the state it was first sent with: the same answer, the context not advanced
            again = c.score(features_request(episodes["b"][4], "r-b", "b", 4)).logit
            assert again == got["b"][4]
        for e in episodes:
            np.testing.assert_allclose(got[e], offline[e], rtol=0, atol=1e-5)
    finally:
        served.stop()


def test_steps_alternating_between_two_replicas_equal_one_replica_and_offline(context_model):
    """What a per-call load balancer does: each step of an episode lands on the other replica."""
    scorer = Scorer.from_checkpoint(context_model)
    keys = StateKeys(b"fleet-key-" * 4)
    steps = make_steps(8, seed=5)
    offline = scorer.score(steps)
    a, b = serve(scorer, context_model, keys=keys), serve(scorer, context_model, keys=keys)
    try:
        with HelpClient(a.address, deadline_s=10.0) as ca, HelpClient(b.address, deadline_s=10.0) as cb:
            state, replies = b"", []
            for i, x in enumerate(steps):
                req = features_request(x, "lb-robot", "lb-ep", i)
                req.episode_state = state  # the state travels: whichever replica took the last step
                reply = (ca if i % 2 == 0 else cb).stub.ScoreStep(req, timeout=10.0)
                replies.append(reply)
                state = reply.episode_state
            summary = cb.end_episode("lb-robot", "lb-ep", "failure", episode_state=state)
        np.testing.assert_allclose([r.logit for r in replies], offline.logits, rtol=0, atol=1e-5)
        assert [r.help for r in replies] == list(offline.help)
        assert summary.episode.steps == 8 and summary.episode.flags == int(np.sum(offline.help))
        assert a.counter("insight_steps_scored_total", transport="grpc") == 4
        assert b.counter("insight_steps_scored_total", transport="grpc") == 4
        assert b.counter("insight_episodes_total", outcome="failure") == 1  # counted where it ended
    finally:
        a.stop()
        b.stop()
