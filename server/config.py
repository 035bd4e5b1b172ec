"""`insight serve` settings: one frozen dataclass, filled from defaults < TOML file < INSIGHT_*
environment variables < command-line flags (the flags are generated from the fields).

`ServeConfig` hands the scoring core and the gRPC server their own option classes (`CoreConfig`,
`GrpcOptions`), defined here beside it: the transports and the core import their options from this
module, and this module imports none of them (nor grpc or torch, so `insight --help` stays light).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from insight_core.config_io import from_dict
from insight_core.errors import InsightError

DISABLED = "none"
ZENOH_LINKS = ("tcp", "udp", "tls", "quic")  # link protocols a listen endpoint may name
ZENOH_ENDPOINT = re.compile(rf"({'|'.join(ZENOH_LINKS)})/(\[[0-9a-fA-F:]+\]|[^/:\[\]#]+):"
                            r"(6553[0-5]|655[0-2]\d|65[0-4]\d\d|6[0-4]\d{3}|[1-5]?\d{1,4})(#.*)?")
# insight_core.runtime.RUNTIMES, repeated here so that this module stays torch-free (a test checks).
RUNTIMES = ("auto", "eager", "compiled", "bf16")
MAX_WORKERS = 254  # worker processes of one sidecar (far beyond any machine's useful count)
MAX_MALLOC_ARENAS = 256  # glibc malloc arenas of one process (its default: 8 per core)
MAX_STEPS_PER_CALL = 256  # steps of one ScoreSteps call, by default (--max-steps-per-call)


@dataclass(frozen=True)
class CoreConfig:
    """Behaviour of the scoring core."""

    max_batch: int = 16  # most steps in one forward pass
    max_queue: int = 64  # most steps waiting for the model; beyond: RESOURCE_EXHAUSTED
    max_queue_per_robot: int = 8  # most waiting steps of one robot (fairness); beyond: the same
    batch_wait_s: float = 0.0  # extra time the batcher waits to fill a batch
    fail_safe: bool = False  # a model error answers help (reason fail_safe) instead of INTERNAL
    request_timeout_s: float = 1.0  # longest a step waits for the model (a shorter client deadline wins)
    keep_warm_s: float = 0.005  # idle model re-run on the latest step this often (0: off; batcher.py)
    inline_gap_s: float = 0.002  # a lone step (this long after the previous) scores on the loop (0: off)
    max_steps_per_call: int = MAX_STEPS_PER_CALL  # most steps of one ScoreSteps call; beyond: refused

    def __post_init__(self) -> None:
        for name in ("max_batch", "max_queue", "max_queue_per_robot", "max_steps_per_call"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise InsightError(name, "an integer >= 1", v)
        for name in ("batch_wait_s", "request_timeout_s", "keep_warm_s", "inline_gap_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not 0 <= v < math.inf:
                raise InsightError(name, "a finite number >= 0", v)


@dataclass(frozen=True)
class GrpcOptions:
    """How the gRPC server listens."""

    address: str = "127.0.0.1:50051"  # host:port; port 0 picks a free one
    max_message_bytes: int = 4 * 1024 * 1024  # receive/send limit; beyond: RESOURCE_EXHAUSTED
    max_concurrent_rpcs: int = 4096  # calls open at once (idle streams too); beyond: RESOURCE_EXHAUSTED
    keepalive_time_s: float = 30.0  # server pings an idle connection this often
    keepalive_timeout_s: float = 10.0  # and drops it when a ping is not answered in time
    min_client_ping_s: float = 5.0  # clients may ping this often without being told off
    max_connection_age_s: float = 0.0  # close a connection after this long, so clients re-resolve (0: never)
    reflection: bool = False  # serve grpc.reflection (service discovery for grpcurl & co.)
    so_reuseport: bool = False  # share the port with sibling worker processes

    def __post_init__(self) -> None:
        for name in ("max_message_bytes", "max_concurrent_rpcs"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise InsightError(name, "an integer >= 1", v)
        for name in ("keepalive_time_s", "keepalive_timeout_s", "min_client_ping_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not v > 0:
                raise InsightError(name, "a number > 0", v)
        v = self.max_connection_age_s
        if not isinstance(v, int | float) or isinstance(v, bool) or not 0 <= v < 2**31 / 1000:
            raise InsightError("max_connection_age_s", "a number of seconds >= 0 (0: never)", v)

    def channel_options(self) -> list[tuple[str, Any]]:
        return [
            ("grpc.max_receive_message_length", self.max_message_bytes),
            ("grpc.max_send_message_length", self.max_message_bytes),
            ("grpc.keepalive_time_ms", int(self.keepalive_time_s * 1000)),
            ("grpc.keepalive_timeout_ms", int(self.keepalive_timeout_s * 1000)),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_recv_ping_interval_without_data_ms", int(self.min_client_ping_s * 1000)),
            ("grpc.http2.max_pings_without_data", 0),
            ("grpc.so_reuseport", int(self.so_reuseport)),
        ] + ([] if not self.max_connection_age_s else [
            # GOAWAY after this age (a client reconnects, to a pod the autoscaler added, say), and
            # calls in flight (a robot's open stream) get as long again to finish
            ("grpc.max_connection_age_ms", int(self.max_connection_age_s * 1000)),
            ("grpc.max_connection_age_grace_ms", int(self.max_connection_age_s * 1000)),
        ])


def _f(default: Any, help_: str) -> Any:
    return field(default=default, metadata={"help": help_})


@dataclass(frozen=True)
class ServeConfig:
    """Every setting of the sidecar; `metadata["help"]` documents each field (and its flag)."""

    model: str | None = _f(None, "checkpoint folder (default: the model shipped in the package)")
    grpc_address: str = _f("127.0.0.1:50051", "gRPC host:port ('none' disables gRPC)")
    zenoh_endpoint: str = _f("tcp/127.0.0.1:7447", "Zenoh listen endpoint ('none' disables Zenoh)")
    zenoh_connect: tuple[str, ...] = _f((), "Zenoh router endpoints to connect to (comma-separated)")
    metrics_address: str = _f("127.0.0.1:9464", "Prometheus /metrics host:port ('none' disables)")
    max_message_bytes: int = _f(4 * 1024 * 1024, "largest accepted request, bytes")
    workers: int = _f(0, "worker processes sharing the gRPC port (0: one per CPU core; 1: a single "
                      "process)")
    reflection: bool = _f(False, "serve gRPC server reflection (for grpcurl and similar tools)")
    max_concurrent_rpcs: int = _f(4096, "gRPC calls open at once, idle streams included; beyond: "
                                  "RESOURCE_EXHAUSTED")
    keepalive_time_s: float = _f(30.0, "gRPC keepalive ping interval, seconds")
    keepalive_timeout_s: float = _f(10.0, "gRPC keepalive ping timeout, seconds")
    max_connection_age_s: float = _f(0.0, "close each gRPC connection after this long, seconds, so "
                                     "clients re-resolve and new replicas get load (0: never)")
    max_batch: int = _f(16, "most steps per model forward pass")
    max_queue: int = _f(64, "most steps waiting for the model; beyond: RESOURCE_EXHAUSTED")
    max_queue_per_robot: int = _f(8, "most waiting steps of one robot (fairness); beyond: the same")
    max_steps_per_call: int = _f(MAX_STEPS_PER_CALL, "most steps of one ScoreSteps call; beyond: "
                                 "INVALID_ARGUMENT (steps beyond --max-queue's room: RESOURCE_EXHAUSTED)")
    batch_wait_s: float = _f(0.0, "extra time the batcher waits to fill a batch, seconds")
    keep_warm_s: float = _f(0.005, "while idle, re-run the model on the latest step this often, for "
                            "up to 1 s after it, so a robot's next step finds it warm (0: off)")
    inline_gap_s: float = _f(0.002, "a step arriving this long after the previous one, with the model "
                             "idle, is scored on the event loop without the hand-off (0: never)")
    state_key_file: str | None = _f(None, "file whose bytes (at least 32) sign episode states; every "
                                    "worker and replica of a fleet shares it (default: a key generated "
                                    "once into ~/.local/state/insight/state.key)")
    state_previous_key_file: str | None = _f(None, "the key before a rotation: states it signed are "
                                             "still accepted")
    zenoh_robots: str = _f("*", "Zenoh key expression for the robot chunk of insight/<robot>/steps "
                           "this replica serves (e.g. 'site-a-$*'); disjoint ones split a fleet")
    fail_safe: bool = _f(False, "answer help (reason fail_safe) when the model fails, not INTERNAL")
    request_timeout_s: float = _f(1.0, "longest a step waits for the model, s (a shorter deadline wins)")
    torch_threads: int = _f(1, "torch intra-op threads of the model (1: steady latency on few cores)")
    malloc_arenas: int = _f(2, "glibc malloc arenas per serving process (0: glibc's default, 8 per "
                            "core or MALLOC_ARENA_MAX); more let freed memory pile up across reloads")
    runtime: str = _f("auto", "model runtime: auto (compiled), eager, compiled (AOTInductor float32) or "
                      "bf16 (reduced precision); a failed compile serves eager (docs/runtime.md)")
    runtime_cache: str | None = _f(None, "folder of compiled model packages "
                                   "(default ~/.cache/insight/runtime)")
    robot_label_cap: int = _f(0, "per-robot step counter for the first N robots (0: off)")
    drain_s: float = _f(1.0, "on shutdown, NOT_SERVING this long before the listener closes, seconds")
    grace_s: float = _f(5.0, "graceful-shutdown time for in-flight calls, seconds")
    record: str | None = _f(None, "folder to record every scored step and episode end into (off when unset)")
    record_max_bytes: int = _f(1 << 30, "most bytes of recorded segments kept; the oldest are deleted beyond")
    tls_cert: str | None = _f(None, "PEM certificate chain of the gRPC listener (and a tls/ Zenoh endpoint)")
    tls_key: str | None = _f(None, "PEM private key of --tls-cert")
    tls_client_ca: str | None = _f(None, "PEM CA bundle clients' certificates must chain to (mutual TLS)")
    auth_token_file: str | None = _f(None, "file holding the bearer token scoring calls must carry")
    admin_token_file: str | None = _f(None, "file holding the AdminService token (without one, "
                                      "AdminService runs only on a loopback-only listener)")
    allow_insecure: tuple[str, ...] = _f((), "listeners (grpc, zenoh, metrics, all) allowed on a "
                                         "non-loopback address without TLS and a token")
    zenoh_allowed_names: tuple[str, ...] = _f((), "Zenoh access control: certificate common names "
                                              "allowed on insight/** (needs --tls-client-ca; empty: any "
                                              "certificate from the CA)")
    log_level: str = _f("INFO", "DEBUG, INFO, WARNING or ERROR")
    log_format: str = _f("json", "json (one object per line) or text")

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            _check_type(f.name, getattr(self, f.name), hints[f.name])
        if self.log_level not in ("DEBUG", "INFO", "WARNING", "ERROR"):
            raise InsightError("log_level", "DEBUG, INFO, WARNING or ERROR", self.log_level)
        if self.log_format not in ("json", "text"):
            raise InsightError("log_format", "json or text", self.log_format)
        if not 0 <= self.workers <= MAX_WORKERS:
            raise InsightError("workers", f"an integer from 0 to {MAX_WORKERS} (0: one per CPU core)",
                               self.workers)
        if self.torch_threads < 1:
            raise InsightError("torch_threads", "an integer >= 1", self.torch_threads)
        if not 0 <= self.malloc_arenas <= MAX_MALLOC_ARENAS:
            raise InsightError("malloc_arenas", f"an integer from 0 to {MAX_MALLOC_ARENAS} (0: glibc's "
                               "default)", self.malloc_arenas)
        if self.runtime not in RUNTIMES:
            raise InsightError("runtime", f"one of {list(RUNTIMES)}", self.runtime)
        if self.record_max_bytes < 1:
            raise InsightError("record_max_bytes", "an integer >= 1 (bytes)", self.record_max_bytes)
        if self.robot_label_cap < 0:
            raise InsightError("robot_label_cap", "an integer >= 0", self.robot_label_cap)
        for name in ("grpc_address", "metrics_address"):
            value = getattr(self, name)
            _, sep, port = value.rpartition(":")
            if value != DISABLED and not (sep and port.isdigit() and int(port) <= 65535):
                raise InsightError(name, f"host:port with a port in 0..65535, or {DISABLED!r}", value)
        if self.zenoh_endpoint != DISABLED and not ZENOH_ENDPOINT.fullmatch(self.zenoh_endpoint):
            raise InsightError("zenoh_endpoint", f"PROTOCOL/host:port with PROTOCOL one of "
                               f"{list(ZENOH_LINKS)} and a port in 0..65535, or {DISABLED!r}",
                               self.zenoh_endpoint)
        if not self.zenoh_robots or "/" in self.zenoh_robots:
            raise InsightError("zenoh_robots", "a key expression for one chunk (no '/'), such as '*' "
                               "or 'site-a-$*'", repr(self.zenoh_robots))
        self.core_config()
        self.grpc_options()

    def core_config(self) -> CoreConfig:
        return CoreConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(CoreConfig)})

    def grpc_options(self) -> GrpcOptions:
        return GrpcOptions(
            address=self.grpc_address if self.grpc_address != DISABLED else "127.0.0.1:0",
            max_message_bytes=self.max_message_bytes, max_concurrent_rpcs=self.max_concurrent_rpcs,
            keepalive_time_s=self.keepalive_time_s, keepalive_timeout_s=self.keepalive_timeout_s,
            max_connection_age_s=self.max_connection_age_s, reflection=self.reflection,
            so_reuseport=self.worker_count() > 1)

    def worker_count(self) -> int:
        """Worker processes to run (`workers`, with 0 meaning one per usable CPU core: the CPUs
        this process may run on, fewer under a cgroup CPU quota such as a Kubernetes limit)."""
        return self.workers or min(usable_cpus(), MAX_WORKERS)


def usable_cpus() -> int:
    """CPUs this process may use: its affinity, capped by a cgroup v2 quota (`cpu.max`)."""
    cpus = len(os.sched_getaffinity(0))
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()
    except (OSError, ValueError):
        return cpus
    if quota == "max":
        return cpus
    return max(1, min(cpus, -(-int(quota) // int(period))))  # ceil: 1.5 CPUs -> 2 workers


def _check_type(name: str, value: Any, hint: Any) -> None:
    args = typing.get_args(hint)
    if typing.get_origin(hint) is tuple:
        ok = isinstance(value, tuple) and all(isinstance(v, str) for v in value)
    elif type(None) in args:  # str | None
        ok = value is None or isinstance(value, str)
    elif hint is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, hint)
    if not ok:
        raise InsightError(name, f"a value of type {getattr(hint, '__name__', hint)}", repr(value))


def parse_text(name: str, text: str, where: str) -> Any:
    """A setting given as text (environment variable or flag) converted to the field's type."""
    hint = typing.get_type_hints(ServeConfig)[name]
    try:
        if typing.get_origin(hint) is tuple:
            return tuple(s.strip() for s in text.split(",") if s.strip())
        if hint is bool:
            if text.lower() not in ("1", "true", "yes", "0", "false", "no"):
                raise ValueError(text)
            return text.lower() in ("1", "true", "yes")
        if hint in (int, float):
            return hint(text)
    except ValueError:
        raise InsightError(where, f"a value of type {getattr(hint, '__name__', hint)}", repr(text)) from None
    return text


def env_name(name: str) -> str:
    return f"INSIGHT_{name.upper()}"


def load_config(path: str | None = None, env: Mapping[str, str] | None = None,
                flags: Mapping[str, Any] | None = None) -> ServeConfig:
    """Defaults < TOML `path` (or $INSIGHT_CONFIG) < INSIGHT_* variables < `flags` (None = unset)."""
    env = os.environ if env is None else env
    path = path or env.get("INSIGHT_CONFIG")
    merged: dict[str, Any] = {}
    if path:
        try:
            with open(path, "rb") as fh:
                merged.update(tomllib.load(fh))
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise InsightError("--config", "a readable TOML file", f"{path}: {e}") from None
    for f in dataclasses.fields(ServeConfig):
        if env_name(f.name) in env:
            merged[f.name] = parse_text(f.name, env[env_name(f.name)], env_name(f.name))
    merged.update({k: v for k, v in (flags or {}).items() if v is not None})
    return from_dict(ServeConfig, merged, "config")
