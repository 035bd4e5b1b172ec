"""The sidecar's Prometheus metrics, on an injected registry (no global state).

With several worker processes, prometheus_client's multiprocess mode (PROMETHEUS_MULTIPROC_DIR,
set by the parent before it starts the workers) makes them one coherent /metrics, served by the
parent: counters and histograms add up, gauges say how they combine (`multiprocess_mode`).

Latency buckets run from 50 us to 100 ms with boundaries at the 1 ms / 2 ms / 5 ms objectives:
prometheus_client's defaults start at 5 ms, useless for a millisecond service. Label values are
bounded: transports, reasons and outcomes are fixed sets; per-robot counts are opt-in with a cap.

Every series with a known label value exists from construction, at 0 (`_known_children`), as
Prometheus's instrumentation advice asks: a rate over a missing series is "No data", not 0. With
workers this matters most: in multiprocess mode a labelled child is written to a worker's file only
once `.labels(...)` was called, so without it a fresh sidecar's /metrics lacked half its families.
"""

from __future__ import annotations

import threading

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

LATENCY_BUCKETS = (50e-6, 100e-6, 200e-6, 300e-6, 500e-6, 750e-6, 1e-3, 1.5e-3, 2e-3, 3e-3, 5e-3,
                   7.5e-3, 10e-3, 20e-3, 50e-3, 100e-3)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)
STEP_BUCKETS = (1, 2, 3, 5, 8, 13, 21, 34, 55, 89, 144, 233, 377)
TRIGGER_BUCKETS = (0, 1, 2, 3, 5, 8, 13, 21, 34, 55, 89)
OTHER_ROBOTS = "_other"
# The `transport` label values: grpc_server.py (unary, stream, ScoreSteps) and zenoh_bridge.py
# (query, pub/sub).
TRANSPORTS = ("grpc", "grpc_stream", "grpc_batch", "zenoh_query", "zenoh_pubsub")
RELOAD_RESULTS = ("ok", "failure")


class Metrics:
    """Every metric family of the service, registered on `registry`."""

    def __init__(self, registry: CollectorRegistry, robot_label_cap: int = 0):
        self.registry = registry
        r = {"registry": registry}
        self.steps_scored = Counter("insight_steps_scored", "Steps scored, by transport",
                                    ["transport"], **r)
        self.help_triggers = Counter("insight_help_triggers", "Steps that asked for help, by reason",
                                     ["reason"], **r)
        self.score_duration = Histogram(
            "insight_score_duration_seconds", "Request received to reply built, by transport",
            ["transport"], buckets=LATENCY_BUCKETS, **r)
        self.model_duration = Histogram("insight_model_duration_seconds",
                                        "Model forward time per batch", buckets=LATENCY_BUCKETS, **r)
        self.batch_size = Histogram("insight_batch_size", "Steps per model batch",
                                    buckets=BATCH_BUCKETS, **r)
        self.episodes = Counter("insight_episodes", "Ended episodes, by outcome", ["outcome"], **r)
        self.time_to_first_help = Histogram(
            "insight_time_to_first_help_steps",
            "1-based count of scored steps up to the first flag, per ended episode with a flag",
            ["outcome"], buckets=STEP_BUCKETS, **r)
        self.episode_triggers = Histogram("insight_episode_triggers", "Flags per ended episode",
                                          ["outcome"], buckets=TRIGGER_BUCKETS, **r)
        self.episodes_started = Counter("insight_episodes_started", "Episodes whose first step was "
                                        "scored (started minus ended: episodes open or abandoned)", **r)
        self.queue_depth = Gauge("insight_queue_depth", "Steps waiting for the model",
                                 multiprocess_mode="livesum", **r)
        self.rejected = Counter("insight_requests_rejected", "Refused requests, by reason",
                                ["reason"], **r)
        self.non_finite = Counter("insight_non_finite_scores", "Steps whose model score was NaN or inf "
                                  "(answered fail-safe help, or refused)", **r)
        self.out_of_range = Counter("insight_out_of_range_steps",
                                    "Scored steps with fewer or more tokens than the model's training steps "
                                    "(its card's token_range), by reason (fewer_tokens, more_tokens)",
                                    ["reason"], **r)
        # A gauge rather than an Info (which multiprocess mode does not carry): same series,
        # insight_model_info{version, kind} = 1.
        self.model_info = Gauge("insight_model_info", "The model serving now", ["version", "kind"],
                                multiprocess_mode="max", **r)
        self._model_labels: tuple[str, str] | None = None
        self.reloads = Counter("insight_model_reloads", "Model reload attempts, by result (ok, failure)",
                               ["result"], **r)
        self.client_fail_safes = Counter(
            "insight_client_fail_safes", "Robots' own fail-safe and refused decisions, by cause (the "
            "status code; reported with their next accepted step)", ["reason"], **r)
        self.serving = Gauge("insight_serving", "1 while a model is loaded and new work is taken, "
                             "0 while draining", multiprocess_mode="livemin", **r)
        self._robot_cap = robot_label_cap
        self._robots: set[str] = set()
        self._robots_lock = threading.Lock()
        per_robot = f"per robot (first {robot_label_cap} robots; the rest as {OTHER_ROBOTS})"
        self.robot_steps = (Counter("insight_robot_steps_scored", f"Steps scored {per_robot}", ["robot"], **r)
                            if robot_label_cap > 0 else None)
        self.robot_help = (Counter("insight_robot_help_triggers", f"Steps that asked for help {per_robot}",
                                   ["robot"], **r)
                           if robot_label_cap > 0 else None)
        for metric, values in self._known_children().items():
            for value in values:
                metric.labels(value)  # the child (every bucket of a histogram's) at 0

    def _known_children(self) -> dict:
        """Each labelled family with one label of a fixed set, and that set."""
        # Imported here: service.py imports this module (and owns REASONS and OUTCOMES).
        from insight_client.decision import CLIENT_FAIL_SAFE_CAUSES
        from insight_core.checkpoint import OUT_OF_RANGE_REASONS
        from insight_server.errors import REJECT_REASONS
        from insight_server.service import OUTCOMES, REASONS

        return {self.steps_scored: TRANSPORTS, self.score_duration: TRANSPORTS,
                self.help_triggers: REASONS, self.rejected: REJECT_REASONS,
                self.episodes: OUTCOMES, self.time_to_first_help: OUTCOMES,
                self.episode_triggers: OUTCOMES, self.out_of_range: OUT_OF_RANGE_REASONS,
                self.reloads: RELOAD_RESULTS, self.client_fail_safes: CLIENT_FAIL_SAFE_CAUSES}

    def set_model(self, version: str, kind: str) -> None:
        if self._model_labels is not None and self._model_labels != (version, kind):
            self.model_info.labels(*self._model_labels).set(0)  # 0 in a multiprocess file,
            self.model_info.remove(*self._model_labels)  # gone from this registry
        self._model_labels = (version, kind)
        self.model_info.labels(version, kind).set(1)

    def count_robot_step(self, robot_id: str, help_: bool) -> None:
        """Per-robot steps and help triggers, only when opted in; robots past the cap share one label."""
        if self.robot_steps is None:
            return
        with self._robots_lock:
            if robot_id not in self._robots and len(self._robots) < self._robot_cap:
                self._robots.add(robot_id)
            label = robot_id if robot_id in self._robots else OTHER_ROBOTS
        self.robot_steps.labels(label).inc()
        if help_:
            self.robot_help.labels(label).inc()
