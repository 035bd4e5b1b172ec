"""Every metric family is on a fresh sidecar's /metrics, at 0, before any traffic: in one process
and with workers (prometheus_client's multiprocess mode writes a labelled child only once it was
created), with every known label value (transports, reasons, outcomes, results)."""

from __future__ import annotations

import re
import urllib.request
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from insight_client.decision import CLIENT_FAIL_SAFE_CAUSES
from insight_core.checkpoint import OUT_OF_RANGE_REASONS
from insight_fleet.process import spawn_sidecar
from insight_server import errors, service
from insight_server.prometheus import RELOAD_RESULTS, TRANSPORTS, Metrics

SERVER = Path(__file__).resolve().parents[2] / "server"

# family -> (label, every value it takes); the sample name that carries one series per value
KNOWN = {
    "insight_steps_scored": ("insight_steps_scored_total", "transport", TRANSPORTS),
    "insight_score_duration_seconds": ("insight_score_duration_seconds_count", "transport", TRANSPORTS),
    "insight_help_triggers": ("insight_help_triggers_total", "reason", service.REASONS),
    "insight_requests_rejected": ("insight_requests_rejected_total", "reason", errors.REJECT_REASONS),
    "insight_episodes": ("insight_episodes_total", "outcome", service.OUTCOMES),
    "insight_time_to_first_help_steps": ("insight_time_to_first_help_steps_count", "outcome",
                                         service.OUTCOMES),
    "insight_episode_triggers": ("insight_episode_triggers_count", "outcome", service.OUTCOMES),
    "insight_out_of_range_steps": ("insight_out_of_range_steps_total", "reason", OUT_OF_RANGE_REASONS),
    "insight_model_reloads": ("insight_model_reloads_total", "result", RELOAD_RESULTS),
    "insight_client_fail_safes": ("insight_client_fail_safes_total", "reason", CLIENT_FAIL_SAFE_CAUSES),
}


def _parse(text: str) -> tuple[dict, dict]:
    """Families by name, and {(sample name, labels): value}, without the `_created` gauges and
    samples (single-process only: multiprocess mode does not carry them)."""
    fams = {f.name: f for f in text_string_to_metric_families(text) if not f.name.endswith("_created")}
    samples = {(s.name, tuple(sorted(s.labels.items()))): s.value
               for f in fams.values() for s in f.samples if not s.name.endswith("_created")}
    return fams, samples


def _assert_known_at_zero(samples: dict) -> None:
    for family, (sample, label, values) in KNOWN.items():
        for value in values:
            assert samples.get((sample, ((label, value),))) == 0, (family, label, value)
    for value in TRANSPORTS:  # a histogram's children come with every bucket
        assert samples[("insight_score_duration_seconds_bucket",
                        (("le", "+Inf"), ("transport", value)))] == 0


def _scrape(port: int) -> str:
    return urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()


def test_transports_are_the_ones_the_transports_pass() -> None:
    """TRANSPORTS names exactly the literal transports grpc_server.py (unary, stream, ScoreSteps)
    and zenoh_bridge.py score with."""
    grpc_src = (SERVER / "grpc_server.py").read_text()
    zenoh_src = (SERVER / "zenoh_bridge.py").read_text()
    used = set(re.findall(r'_score\(data, context, "(\w+)"\)', grpc_src))
    used |= set(re.findall(r'score_steps_async\(request\.steps, "(\w+)"', grpc_src))  # ScoreSteps
    used |= set(re.findall(r'self\.handle\(.*, "(\w+)", t0\)', zenoh_src))
    assert used == set(TRANSPORTS)


def test_a_fresh_registry_has_every_known_series_at_zero() -> None:
    registry = CollectorRegistry()
    Metrics(registry)
    _, samples = _parse(generate_latest(registry).decode())
    _assert_known_at_zero(samples)


@pytest.mark.slow
def test_one_worker_and_two_workers_show_the_same_families_at_start(checkpoint) -> None:
    scraped = {}
    for workers in ("1", "2"):
        with spawn_sidecar(checkpoint, "--workers", workers) as sidecar:
            scraped[workers] = _parse(_scrape(sidecar.metrics_port))
    (fams1, samples1), (fams2, samples2) = scraped["1"], scraped["2"]
    insight1 = {n for n in fams1 if n.startswith("insight_")}
    insight2 = {n for n in fams2 if n.startswith("insight_")}
    assert insight1 <= insight2, f"missing with 2 workers: {sorted(insight1 - insight2)}"
    for name in insight1:
        assert fams1[name].type == fams2[name].type, name
    assert set(KNOWN) <= insight1
    for samples in (samples1, samples2):
        _assert_known_at_zero(samples)
    # every series of one process is there with two, at the same value (no traffic: 0, or the
    # serving / model-info gauges' 1)
    ours1 = {k: v for k, v in samples1.items() if k[0].startswith("insight_")}
    missing = sorted(k for k in ours1 if k not in samples2)
    assert not missing, f"series missing with 2 workers: {missing[:10]}"
    assert {k: samples2[k] for k in ours1} == ours1
