"""ZenohHelpClient: the same decisions and fail-safe as HelpClient, against a real sidecar's Zenoh
endpoint (explicit loopback endpoints, scouting off): healthy, down (nothing listening) and slow
(the real sidecar frozen with SIGSTOP)."""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest

from insight_client.decision import RequestRejected
from insight_client.payload import features_request
from tests.client.conftest import free_port, stopped

pytest.importorskip("zenoh")
from insight_client.zenoh_client import ZenohHelpClient  # noqa: E402

MARGIN_S = 1.0  # scheduling slack on a loaded machine (see test_fail_safe.py)


def _req(step: np.ndarray, robot: str):
    return features_request(step, robot, uuid.uuid4().hex[:10], 0)


def test_zenoh_healthy_then_slow(sidecar, steps):
    proc, endpoint = sidecar
    with ZenohHelpClient(endpoint, deadline_s=0.2) as z:
        z.wait_ready(10)
        d = z.decide(_req(steps[0], "zh"), deadline_s=2.0)
        assert d.scored and d.source == "sidecar" and d.probability is not None and d.model_version
        bad = features_request(np.full((3, 4), np.nan, np.float32), "zh", "bad", 0)
        refused = z.decide(bad, deadline_s=2.0)  # a refusal is help, never an exception
        assert refused.help and refused.reason == "rejected" and refused.error.startswith("INVALID_ARGUMENT")
        assert z.decider.rejections.total == 1
        z.decider.strict = True
        with pytest.raises(RequestRejected, match="INVALID_ARGUMENT"):
            z.decide(bad, deadline_s=2.0)
        z.decider.strict = False
        with stopped(proc):
            for policy_help, policy in ((True, "ask_for_help"), (False, "proceed")):
                z.fail_safe = policy
                start = time.monotonic()
                d = z.decide(_req(steps[1], "zh"))
                wall = time.monotonic() - start
                assert not d.scored and d.fail_safe and d.source == "client" and d.help is policy_help
                assert d.error.startswith("DEADLINE_EXCEEDED: Timeout") and d.probability is None
                assert wall < 0.2 + MARGIN_S


def test_zenoh_down(steps):
    with ZenohHelpClient(f"tcp/127.0.0.1:{free_port()}", deadline_s=0.2) as z:
        start = time.monotonic()
        d = z.decide(_req(steps[2], "zd"))
        assert time.monotonic() - start < 0.2 + MARGIN_S
        assert d.fail_safe and not d.scored and d.help and d.error.startswith("UNAVAILABLE")
