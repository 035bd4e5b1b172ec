"""The desk's Prometheus metrics (`insight_desk_*`, docs/desk.md "Metrics"), on a registry of its
own. The open-request gauges are read from the database at scrape time by a collector, so every
replica on one database reports the same queue; counters are per process (sum them over replicas).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily

MAX_MODEL_VERSIONS = 32  # distinct model_version label values; the rest are "other"
ERROR_CAUSES = ("bad_request", "unauthorized", "forbidden", "not_found", "conflict", "too_large", "too_many",
                "overloaded", "database", "internal")
TIME_TO_ANSWER_BUCKETS = (1, 2, 5, 10, 20, 30, 60, 120, 300, 600, 1800, 3600)


class _QueueCollector:
    """insight_desk_open_requests, _oldest_open_request_age_seconds and _database_up, read now."""

    def __init__(self, open_stats: Callable[[], tuple[int, float | None]], clock: Callable[[], float]):
        self.open_stats = open_stats
        self.clock = clock

    def describe(self):  # no scrape at registration
        return [GaugeMetricFamily("insight_desk_open_requests", ""),
                GaugeMetricFamily("insight_desk_oldest_open_request_age_seconds", ""),
                GaugeMetricFamily("insight_desk_database_up", "")]

    def collect(self):
        try:
            count, oldest = self.open_stats()
            up = 1
        except Exception:  # noqa: BLE001 (the database is down: say so, report no queue)
            up = 0
        yield GaugeMetricFamily("insight_desk_database_up",
                                "1 when the database answered this scrape's query, else 0", value=up)
        if up:
            yield GaugeMetricFamily("insight_desk_open_requests",
                                    "help requests waiting for an operator (from the database)", value=count)
            age = 0.0 if oldest is None else max(0.0, self.clock() - oldest)
            yield GaugeMetricFamily("insight_desk_oldest_open_request_age_seconds",
                                    "seconds the oldest open request has waited (0 when none)", value=age)


class DeskMetrics:
    def __init__(self, open_stats: Callable[[], tuple[int, float | None]],
                 clock: Callable[[], float] = time.time):
        self.registry = CollectorRegistry()
        r = self.registry
        self.raised = Counter("insight_desk_requests_raised_total",
                              "help requests created (a retry of the same request is not counted)",
                              registry=r)
        self.time_to_answer = Histogram("insight_desk_time_to_answer_seconds",
                                        "answered_at - raised_at of each answer given by this replica",
                                        buckets=TIME_TO_ANSWER_BUCKETS, registry=r)
        self.answers = Counter("insight_desk_answers_total", "answers given, by kind and model version",
                               ["answer", "model_version"], registry=r)
        self.errors = Counter("insight_desk_errors_total", "requests the desk refused or failed, by cause",
                              ["cause"], registry=r)
        self.waiters = Gauge("insight_desk_answer_waiters", "long polls waiting for an answer now",
                             registry=r)
        for cause in ERROR_CAUSES:
            self.errors.labels(cause)
        r.register(_QueueCollector(open_stats, clock))
        self._versions: set[str] = set()
        self._lock = threading.Lock()

    def model_version_label(self, version: str) -> str:
        """`version` while fewer than MAX_MODEL_VERSIONS are in use, else "other"; "" is "unknown"."""
        version = version or "unknown"
        with self._lock:
            if version in self._versions:
                return version
            if len(self._versions) < MAX_MODEL_VERSIONS:
                self._versions.add(version)
                return version
        return "other"

    def answered(self, row: dict) -> None:
        self.answers.labels(row["answer"], self.model_version_label(row["model_version"])).inc()
        self.time_to_answer.observe(max(0.0, row["answered_at"] - row["raised_at"]))

    def error(self, cause: str) -> None:
        self.errors.labels(cause if cause in ERROR_CAUSES else "internal").inc()

    def render(self) -> bytes:
        """The exposition text (queries the database: call it off the event loop)."""
        return generate_latest(self.registry)

