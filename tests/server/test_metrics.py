"""/metrics after a scripted episode: parsed with prometheus_client's parser, every family present
with the values the script implies; `promtool check metrics` where promtool is installed."""

from __future__ import annotations

import shutil
import subprocess
import urllib.request

import grpc
import numpy as np
import pytest
from prometheus_client import start_http_server
from prometheus_client.parser import text_string_to_metric_families

from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_core.scoring import Scorer

from .conftest import serve

FAMILIES = {
    "insight_steps_scored": "counter", "insight_help_triggers": "counter",
    "insight_score_duration_seconds": "histogram", "insight_model_duration_seconds": "histogram",
    "insight_batch_size": "histogram", "insight_episodes": "counter",
    "insight_time_to_first_help_steps": "histogram", "insight_episode_triggers": "histogram",
    "insight_episodes_started": "counter", "insight_queue_depth": "gauge",
    "insight_requests_rejected": "counter", "insight_serving": "gauge",
    "insight_model_reloads": "counter",
    # prometheus_client's Info: exposed as the gauge insight_model_info{version, kind} = 1
    "insight_model_info": "gauge",
}


@pytest.fixture(scope="module")
def scraped(checkpoint, steps):
    """Run one episode (steps, one decode failure, one bad step, end as failure), scrape /metrics."""
    s = serve(Scorer.from_checkpoint(checkpoint), checkpoint)
    http, _ = start_http_server(0, addr="127.0.0.1", registry=s.registry)
    try:
        with HelpClient(s.address, deadline_s=1.0) as c:
            c.start_episode("m-robot", "ep-1", "pick the cube")
            replies = [c.score(features_request(x, "m-robot", "ep-1", i)) for i, x in enumerate(steps)]
            replies.append(c.score(features_request(steps[0], "m-robot", "ep-1", len(steps),
                                                    decode_failed=True)))
            with pytest.raises(grpc.RpcError):
                c.score(features_request(np.full((5, 4), np.nan, np.float32), "m-robot", "ep-1", 99))
            summary = c.end_episode("m-robot", "ep-1", "failure")
        url = f"http://127.0.0.1:{http.server_port}/metrics"
        text = urllib.request.urlopen(url, timeout=5).read().decode()
        return text, replies, summary
    finally:
        http.shutdown()
        http.server_close()
        s.stop()


def _samples(text: str) -> dict:
    fams = {f.name: f for f in text_string_to_metric_families(text)}
    return fams, {(smp.name, tuple(sorted(smp.labels.items()))): smp.value
                  for f in fams.values() for smp in f.samples}


def test_every_family_is_exported(scraped):
    fams, _ = _samples(scraped[0])
    for name, kind in FAMILIES.items():
        assert name in fams, name
        assert fams[name].type == kind, name


def test_values_follow_the_episode(scraped):
    text, replies, summary = scraped
    _, v = _samples(text)
    n = len(replies)
    flags = sum(r.help for r in replies)
    model_flags = sum(r.help for r in replies[:-1])
    first = next(i for i, r in enumerate(replies) if r.help) + 1
    assert v[("insight_steps_scored_total", (("transport", "grpc"),))] == n
    assert v[("insight_help_triggers_total", (("reason", "model"),))] == model_flags
    assert v[("insight_help_triggers_total", (("reason", "decode_failure"),))] == 1
    assert v[("insight_requests_rejected_total", (("reason", "invalid_argument"),))] == 1
    assert v[("insight_episodes_total", (("outcome", "failure"),))] == 1
    assert summary.episode.steps == n and summary.episode.flags == flags
    assert v[("insight_episode_triggers_sum", (("outcome", "failure"),))] == flags
    assert v[("insight_time_to_first_help_steps_sum", (("outcome", "failure"),))] == first
    assert v[("insight_time_to_first_help_steps_count", (("outcome", "failure"),))] == 1
    assert v[("insight_score_duration_seconds_count", (("transport", "grpc"),))] == n
    assert v[("insight_batch_size_sum", ())] == n  # each step scored once, alone or batched
    assert v[("insight_model_duration_seconds_count", ())] == v[("insight_batch_size_count", ())]
    assert v[("insight_episodes_started_total", ())] == 1
    assert v[("insight_queue_depth", ())] == 0
    assert v[("insight_serving", ())] == 1
    info = [k for k in v if k[0] == "insight_model_info"]
    assert len(info) == 1 and dict(info[0][1])["version"] == replies[0].model_version
    assert dict(info[0][1])["kind"] == "strong"
    # sub-millisecond buckets exist and hold observations
    assert ("insight_score_duration_seconds_bucket", (("le", "5e-05"), ("transport", "grpc"))) in v
    assert v[("insight_score_duration_seconds_bucket", (("le", "0.1"), ("transport", "grpc")))] == n


def test_label_values_stay_in_the_known_sets(scraped):
    """Traffic adds no label value beyond those created at 0 at start (test_metrics_startup.py)."""
    from .test_metrics_startup import KNOWN

    fams, _ = _samples(scraped[0])
    for family, (_, label, values) in KNOWN.items():
        seen = {smp.labels[label] for smp in fams[family].samples if label in smp.labels}
        assert seen == set(values), (family, seen ^ set(values))


@pytest.mark.skipif(shutil.which("promtool") is None, reason="promtool not installed (Debian: prometheus)")
def test_promtool_check_metrics(scraped):
    out = subprocess.run(["promtool", "check", "metrics"], input=scraped[0], capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0, out.stdout + out.stderr
