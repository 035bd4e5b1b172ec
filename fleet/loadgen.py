"""The fleet simulator: dataset episodes replayed as N robots at a fixed step rate.

Each robot is a control loop: a step is due one period after the previous one went out, and
goes out then or, when the previous reply (or its deadline, `timeout_s`) came later than that,
right after it (no burst to catch up); a robot never has two steps in flight, as a real one
waits for its answer before it acts. A step sent more than one period after its due time
counts in `late_steps`, so a slow sidecar shows up in the report instead of as refusals of
overtaking steps. Latency is measured from the actual send. Every episode is opened with
StartEpisode and closed with EndEpisode carrying the episode's real outcome. The replayed
payload is the recorded top-K logits with log-normaliser and entropy (form 2, exact) where the
dataset has them, else the features (form 1). Bounded: robots, rate and duration are capped
and only loopback addresses are accepted unless `allow_remote` is set (e.g. inside compose).

Service-level objectives (`slo`, `insight fleet --slo`) make a run a CI gate, as ghz's or k6's
thresholds do: each is `METRIC OP NUMBER` (`errors==0`, `p99_ms<=50`, `answered>=0.99`) over a
figure of the report (`SLO_METRICS`; OP one of <= >= == < >, and `=` reads as `==`). The
report's `slo` section lists each objective with its measured value and whether it passed; a
metric with no value (latency when nothing was answered) fails.
"""

from __future__ import annotations

import asyncio
import collections
import math
import operator
import re
import time
from collections.abc import Callable
from dataclasses import dataclass

import grpc
import grpc.aio
import numpy as np

from insight_client import payload
from insight_client.net import is_loopback
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc
from insight_core.errors import InsightError
from insight_core.research.datasets import read_dataset
from insight_core.research.records import EpisodeRecord

TRANSPORTS = ("grpc", "stream", "zenoh")
OUTCOMES = {0: pb.OUTCOME_SUCCESS, 1: pb.OUTCOME_FAILURE, -1: pb.OUTCOME_UNKNOWN}
MAX_ROBOTS, MAX_RATE_HZ, MAX_DURATION_S = 1000, 1000.0, 3600.0


def _share(part: int, whole: int) -> float | None:
    return part / whole if whole else None


def _step_errors(report: dict) -> int:
    """Errors of the steps themselves (StartEpisode / EndEpisode errors are keyed `Call:CODE`)."""
    return sum(n for code, n in report["errors"].items() if ":" not in code)


# What an objective can gate on, each read from the report.
SLO_METRICS: dict[str, Callable[[dict], float | None]] = {
    "errors": lambda r: r["error_count"],  # every error, episode calls included
    "error_rate": lambda r: _share(_step_errors(r), r["offered_steps"]),  # step errors per offered step
    "answered": lambda r: _share(r["completed_steps"], r["offered_steps"]),  # answered / offered
    "late": lambda r: _share(r["late_steps"], r["offered_steps"]),  # late / offered
    "steps_per_s": lambda r: r["achieved_rate_hz"],  # answered steps per second
    "p50_ms": lambda r: r["latency_ms"]["p50"],
    "p90_ms": lambda r: r["latency_ms"]["p90"],
    "p99_ms": lambda r: r["latency_ms"]["p99"],
    "p999_ms": lambda r: r["latency_ms"]["p99_9"],
    "max_ms": lambda r: r["latency_ms"]["max"],
    "mean_ms": lambda r: r["latency_ms"]["mean"],
}
SLO_OPERATORS: dict[str, Callable[[float, float], bool]] = {
    "<=": operator.le, ">=": operator.ge, "==": operator.eq, "<": operator.lt, ">": operator.gt,
}
_OBJECTIVE = re.compile(r"\s*([A-Za-z_][A-Za-z0-9_]*)\s*(.*?)\s*$")
_SLO_SYNTAX = "METRIC OP NUMBER such as 'p99_ms<=50'"


@dataclass(frozen=True)
class Objective:
    """One service-level objective: `metric op threshold`."""

    metric: str
    op: str
    threshold: float
    text: str = ""  # as written (without spaces)

    def __str__(self) -> str:
        return self.text or f"{self.metric}{self.op}{self.threshold!r}"

    def check(self, report: dict) -> dict:
        """This objective against a run's report: the measured value and whether it passed."""
        value = SLO_METRICS[self.metric](report)
        passed = value is not None and SLO_OPERATORS[self.op](value, self.threshold)
        return {"objective": str(self), "metric": self.metric, "op": self.op, "threshold": self.threshold,
                "value": value, "pass": bool(passed)}


def parse_objective(text: object) -> Objective:
    """`errors==0`, `p99_ms <= 50`, `answered>=0.99`: InsightError naming --slo for anything else."""
    m = _OBJECTIVE.fullmatch(text) if isinstance(text, str) else None
    if m is None:
        raise InsightError("--slo", _SLO_SYNTAX, repr(text))
    metric, rest = m.groups()
    if metric not in SLO_METRICS:
        raise InsightError("--slo", f"a metric of {list(SLO_METRICS)} ({_SLO_SYNTAX})", repr(text))
    op = next((o for o in SLO_OPERATORS if rest.startswith(o)), None)
    written = op
    if op is None and rest.startswith("="):
        op, written = "==", "="  # `errors=0` reads as `errors==0`
    if op is None:
        raise InsightError("--slo", f"an operator of {list(SLO_OPERATORS)} after {metric} (quote it "
                           "in a shell)", repr(text))
    number = rest[len(written):].strip()
    try:
        threshold = float(number)
    except ValueError:
        threshold = math.nan
    if not math.isfinite(threshold):
        raise InsightError("--slo", f"a finite number after {metric}{written}", repr(text))
    return Objective(metric, op, threshold, "".join(text.split()))


def check_objectives(report: dict, objectives) -> dict:
    """The report's `slo` section: every objective's verdict and whether all passed."""
    results = [o.check(report) for o in objectives]
    return {"pass": all(r["pass"] for r in results), "objectives": results}


@dataclass(frozen=True)
class FleetConfig:
    """One simulated fleet run."""

    # The sidecar: gRPC host:port, or a Zenoh endpoint such as tcp/127.0.0.1:7447 for zenoh.
    address: str
    # Rollout dataset (insight_core.research.datasets) whose episodes are replayed.
    data: str
    # Concurrent robots.
    robots: int = 10
    # Steps per second per robot.
    rate_hz: float = 10.0
    # Length of the run, seconds.
    duration_s: float = 60.0
    # grpc (unary ScoreStep), stream (one StreamSteps per robot) or zenoh (queryable).
    transport: str = "grpc"
    # Deadline of each call, seconds.
    timeout_s: float = 1.0
    # gRPC address for StartEpisode / EndEpisode under zenoh (None: episodes open implicitly and
    # expire on the sidecar without an outcome).
    control_address: str | None = None
    # Accept non-loopback addresses (a compose network, a test host).
    allow_remote: bool = False
    # Service-level objectives, as --slo takes them ("errors==0", "p99_ms<=50"); a run that
    # misses one has `slo.pass` false in its report (and `insight fleet` exits 1).
    slo: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if isinstance(self.slo, str):
            object.__setattr__(self, "slo", (self.slo,))
        object.__setattr__(self, "slo", tuple(self.slo))
        for text in self.slo:
            parse_objective(text)
        if self.transport not in TRANSPORTS:
            raise InsightError("transport", f"one of {list(TRANSPORTS)}", self.transport)
        if not 1 <= self.robots <= MAX_ROBOTS:
            raise InsightError("robots", f"1 to {MAX_ROBOTS}", self.robots)
        if not 0 < self.rate_hz <= MAX_RATE_HZ:
            raise InsightError("rate_hz", f"in (0, {MAX_RATE_HZ}]", self.rate_hz)
        if not 0 < self.duration_s <= MAX_DURATION_S:
            raise InsightError("duration_s", f"in (0, {MAX_DURATION_S}] seconds", self.duration_s)
        if not self.timeout_s > 0:
            raise InsightError("timeout_s", "> 0 seconds", self.timeout_s)
        if not self.allow_remote:
            for name in ("address", "control_address"):
                value = getattr(self, name)
                if value is not None and not is_loopback(value):
                    raise InsightError(name, "a loopback address (or allow_remote)", value)


def step_template(step) -> pb.StepRequest:
    """The request of one recorded step, without robot / episode ids (filled per send)."""
    if step.top_k_logits is not None and step.log_normalizer is not None:
        return payload.top_k_request(
            step.top_k_logits,
            step.log_normalizer,
            step.entropy,
            "",
            "",
            step.index,
            chosen_logit=step.chosen_logit,
            decode_failed=step.decode_failed,
        )
    return payload.features_request(step.features, "", "", step.index, decode_failed=step.decode_failed)


class LatencyTally:
    """Latencies from the send, errors by status code, help flags, late sends."""

    def __init__(self) -> None:
        self.latencies: list[float] = []
        self.errors: collections.Counter[str] = collections.Counter()
        self.offered = 0
        self.late = 0
        self.help = 0
        self.episodes: collections.Counter[str] = collections.Counter()

    def reply(self, sent: float, reply: pb.StepReply) -> pb.StepReply:
        self.latencies.append(time.perf_counter() - sent)
        self.help += reply.help
        return reply

    def error(self, code: str) -> None:
        self.errors[code] += 1


async def _control(stub, call: str, request, tally: LatencyTally, timeout_s: float):
    try:
        return await getattr(stub, call)(request, timeout=timeout_s)
    except grpc.aio.AioRpcError as e:
        tally.error(f"{call}:{e.code().name}")
        return None


class _Unary:
    def __init__(self, stub, timeout_s: float):
        self.stub, self.timeout_s = stub, timeout_s

    async def send(self, req: pb.StepRequest, sent: float, rec: LatencyTally) -> pb.StepReply | None:
        try:
            return rec.reply(sent, await self.stub.ScoreStep(req, timeout=self.timeout_s))
        except grpc.aio.AioRpcError as e:
            rec.error(e.code().name)
            return None

    async def close(self) -> None:
        pass


class _StreamEnded(Exception):
    def __init__(self, code: str):
        super().__init__(code)
        self.code = code


class _Stream:
    """One StreamSteps call per robot; replies come in order, one per step. A step whose reply
    misses its deadline counts as DEADLINE_EXCEEDED and its late reply is ignored."""

    def __init__(self, stub, timeout_s: float, stream_deadline_s: float):
        self.stub, self.timeout_s, self.stream_deadline_s = stub, timeout_s, stream_deadline_s
        self.call = None
        self.pending: collections.deque[asyncio.Future] = collections.deque()
        self.reader: asyncio.Task | None = None

    async def _read(self, call, pending: collections.deque[asyncio.Future]) -> None:
        code = "UNAVAILABLE"  # the stream ended without a status (closed under us)
        try:
            async for reply in call:
                fut = pending.popleft()
                if not fut.done():
                    fut.set_result(reply)
        except grpc.aio.AioRpcError as e:
            code = e.code().name
        if self.call is call:
            self.call = None
        while pending:
            fut = pending.popleft()
            if not fut.done():
                fut.set_exception(_StreamEnded(code))

    async def send(self, req: pb.StepRequest, sent: float, rec: LatencyTally) -> pb.StepReply | None:
        if self.call is None:
            # The stream's own deadline only bounds a hung sidecar; steps are timed one by one.
            self.call = self.stub.StreamSteps(timeout=self.stream_deadline_s)
            self.pending = collections.deque()  # this call's steps awaiting their replies
            self.reader = asyncio.ensure_future(self._read(self.call, self.pending))
        fut = asyncio.get_running_loop().create_future()
        self.pending.append(fut)
        try:
            await self.call.write(req)
            return rec.reply(sent, await asyncio.wait_for(asyncio.shield(fut), self.timeout_s))
        except TimeoutError:
            fut.cancel()  # its reply, when it comes, is dropped
            rec.error("DEADLINE_EXCEEDED")
        except _StreamEnded as e:
            rec.error(e.code)
        except (grpc.aio.AioRpcError, asyncio.InvalidStateError):
            fut.cancel()
            rec.error("UNAVAILABLE")
            self.call = None
        return None

    async def close(self) -> None:
        if self.call is not None:
            await self.call.done_writing()
        if self.reader is not None:
            await asyncio.wait_for(self.reader, timeout=max(self.timeout_s, 1.0) * 5)


class _Zenoh:
    """Queries `insight/<robot_id>/score`; replies arrive on Zenoh's threads."""

    def __init__(self, session, timeout_s: float):
        self.session, self.timeout_s = session, timeout_s

    async def send(self, req: pb.StepRequest, sent: float, rec: LatencyTally) -> pb.StepReply | None:
        import zenoh

        loop = asyncio.get_running_loop()
        done: asyncio.Future[bytes | None] = loop.create_future()
        got: list[bytes] = []

        def on_reply(r) -> None:
            got.append(r.ok.payload.to_bytes() if r.ok is not None else b"")

        def on_drop() -> None:
            loop.call_soon_threadsafe(lambda: done.done() or done.set_result(got[0] if got else None))

        self.session.get(
            f"insight/{req.robot_id}/score",
            zenoh.handlers.Callback(on_reply, on_drop),
            payload=req.SerializeToString(),
            timeout=self.timeout_s,
        )
        raw = await done
        if not raw:
            rec.error("DEADLINE_EXCEEDED" if raw is None else "UNKNOWN")
            return None
        answer = pb.ZenohReply.FromString(raw)
        if answer.WhichOneof("result") == "error":
            rec.error(answer.error.code)
            return None
        return rec.reply(sent, answer.reply)

    async def close(self) -> None:
        pass


async def _robot(
    r: int,
    cfg: FleetConfig,
    episodes: list[tuple[EpisodeRecord, list[pb.StepRequest]]],
    sender,
    control,
    t0: float,
    end: float,
    rec: LatencyTally,
) -> None:
    """A control loop: each step is due one period after the previous one went out (the first at
    t0) and is sent once the previous reply came back (or timed out), so a late reply delays
    the next step instead of two steps racing; StartEpisode and EndEpisode take no slot."""
    period = 1.0 / cfg.rate_hz
    robot_id = f"sim-robot-{r:04d}"
    due, cycle = t0, 0
    while True:
        episode, templates = episodes[(r + cycle * cfg.robots) % len(episodes)]
        episode_id = f"{episode.episode_id}-r{r}-c{cycle}"
        if max(due, time.perf_counter()) + len(templates) * period > end:
            return  # the next episode would not finish inside the run
        started = None
        if control is not None:
            started = await _control(
                control,
                "StartEpisode",
                pb.StartEpisodeRequest(robot_id=robot_id, episode_id=episode_id, task=episode.task),
                rec,
                cfg.timeout_s,
            )
        rec.episodes["started"] += 1
        # the episode's state: StartEpisode's (it covers a first step whose reply is lost), then
        # each reply's, sent back with the next step
        state = b"" if started is None else started.episode_state
        for template in templates:
            now = time.perf_counter()
            if now < due:
                await asyncio.sleep(due - now)
            elif now > due + period:  # the previous reply came back after this step was due
                rec.late += 1
            req = pb.StepRequest()
            req.CopyFrom(template)
            req.robot_id, req.episode_id, req.task = robot_id, episode_id, episode.task
            req.episode_state = state
            rec.offered += 1
            sent = time.perf_counter()
            due = max(due, sent) + period
            reply = await sender.send(req, sent, rec)
            if reply is not None:
                state = reply.episode_state
        if control is not None:
            summary = await _control(
                control,
                "EndEpisode",
                pb.EndEpisodeRequest(
                    robot_id=robot_id, episode_id=episode_id, outcome=OUTCOMES[episode.outcome],
                    episode_state=state,
                ),
                rec,
                cfg.timeout_s,
            )
            if summary is not None:
                outcome = pb.Outcome.Name(summary.outcome).removeprefix("OUTCOME_").lower()
                rec.episodes[f"ended_{outcome}"] += 1
        cycle += 1


async def _run(cfg: FleetConfig, episodes) -> tuple[LatencyTally, float]:
    rec = LatencyTally()
    channels: list[grpc.aio.Channel] = []
    zenoh_session = None

    def channel(address: str) -> grpc.aio.Channel:
        # Every robot its own connection, as robots on their own machines have (gRPC would
        # otherwise share one connection among the channels of a process).
        ch = grpc.aio.insecure_channel(address, options=[("grpc.use_local_subchannel_pool", 1)])
        channels.append(ch)
        return ch

    try:
        if cfg.transport == "zenoh":
            import zenoh

            from insight_client.zenoh_client import zenoh_config

            zenoh_session = zenoh.open(zenoh_config([], [cfg.address]))
        senders, controls = [], []
        for _ in range(cfg.robots):
            if cfg.transport == "zenoh":
                senders.append(_Zenoh(zenoh_session, cfg.timeout_s))
                ctl = cfg.control_address
                controls.append(pb_grpc.HelpServiceStub(channel(ctl)) if ctl else None)
            else:
                stub = pb_grpc.HelpServiceStub(channel(cfg.address))
                streaming = cfg.transport == "stream"
                senders.append(
                    _Stream(stub, cfg.timeout_s, cfg.duration_s + 30.0)
                    if streaming
                    else _Unary(stub, cfg.timeout_s)
                )
                controls.append(stub)
        for ch in channels:
            await asyncio.wait_for(ch.channel_ready(), timeout=10)
        start = time.perf_counter()
        end = start + cfg.duration_s
        period = 1.0 / cfg.rate_hz
        # Robots start spread over one period, as a real fleet's clocks are.
        await asyncio.gather(
            *(
                _robot(r, cfg, episodes, senders[r], controls[r], start + period * r / cfg.robots, end, rec)
                for r in range(cfg.robots)
            )
        )
        for s in senders:
            await s.close()
        return rec, time.perf_counter() - start
    finally:
        for ch in channels:
            await ch.close()
        if zenoh_session is not None:
            zenoh_session.close()


def run_fleet(cfg: FleetConfig) -> dict:
    """Run the fleet and return its report (JSON-ready)."""
    dataset = read_dataset(cfg.data)
    episodes = [(e, [step_template(s) for s in e.steps]) for e in dataset.episodes if e.steps]
    if not episodes:
        raise InsightError("data", "a dataset with at least one non-empty episode", cfg.data)
    longest = max(len(t) for _, t in episodes)
    if longest / cfg.rate_hz > cfg.duration_s:
        raise InsightError(
            "duration_s",
            f">= {longest / cfg.rate_hz:.1f} s (the longest episode at {cfg.rate_hz} Hz)",
            cfg.duration_s,
        )
    rec, elapsed = asyncio.run(_run(cfg, episodes))
    lat = np.array(rec.latencies) * 1000.0
    quantiles = {
        f"p{q}": float(np.percentile(lat, float(q.replace("_", ".")))) if lat.size else None
        for q in ("50", "90", "99", "99_9")
    }
    report = {
        "transport": cfg.transport,
        "robots": cfg.robots,
        "rate_hz": cfg.rate_hz,
        "duration_s": cfg.duration_s,
        "elapsed_s": round(elapsed, 3),
        "offered_steps": rec.offered,
        "late_steps": rec.late,
        "offered_rate_hz": rec.offered / elapsed,
        "completed_steps": len(rec.latencies),
        "achieved_rate_hz": len(rec.latencies) / elapsed,
        "errors": dict(rec.errors),
        "error_count": sum(rec.errors.values()),
        "latency_ms": {
            **quantiles,
            "max": float(lat.max()) if lat.size else None,
            "mean": float(lat.mean()) if lat.size else None,
        },
        "help_steps": rec.help,
        "episodes": dict(rec.episodes),
    }
    report["slo"] = check_objectives(report, [parse_objective(t) for t in cfg.slo])
    return report
