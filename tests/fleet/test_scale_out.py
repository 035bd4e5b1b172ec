"""Scale-out with no stickiness: real `insight serve` replicas sharing one state key.

Two replicas (two workers each, one `--state-key-file`) serve one fleet of SDK robots, half of
them through nginx (`grpc_pass`, the shipped deploy/nginx/grpc-proxy.conf rendered by
deploy/nginx/render.py: every call balanced) and half through gRPC's own client-side
`round_robin` over both replicas' addresses, in one run. What is checked:

- every decision equals offline scoring of its whole episode (`Scorer` over the episode's step
  features in order, the shipped context model: each step reads the steps before it, so a
  decision that lost its episode's context would differ), and every EndEpisode summary equals
  the offline count of steps, flags and first help;
- every robot's steps landed on both replicas (per-robot /metrics), so an episode moved between
  replicas at almost every step;
- `kill -9` of one replica mid-run: each step it had in flight gets the SDK's fail-safe
  (`scored=False`) within its deadline; the robots go on through the survivor with their
  context intact (the same offline equality), and every episode ended after the kill is counted
  in the survivor's /metrics (insight_episodes_total, insight_time_to_first_help_steps);
- a third replica started mid-run (`--max-connection-age-s 2` on every replica) takes a share.

And over Zenoh: two replicas splitting the robots by `--zenoh-robots`, each published step
scored exactly once, by the replica of its robot; a query gets exactly one reply.

A robot whose step is answered by the fail-safe sends the same step again (same index, the same
episode_state: the SDK's retry), so that each episode's scored steps are the dataset's steps in
order and the offline reference stays the whole episode.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import importlib.util
import os
import secrets
import shutil
import signal
import socket
import subprocess
import threading
import time
import urllib.request
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import grpc.aio
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from insight_client.aio_client import AsyncHelpClient
from insight_client.decision import HelpDecision
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.zenoh_client import ZenohHelpClient
from insight_core.checkpoint import Threshold, load_checkpoint, save_checkpoint
from insight_core.default_model import default_model_path
from insight_core.features import features_from_topk
from insight_core.research.datasets import read_dataset
from insight_core.scoring import Scorer
from insight_fleet.loadgen import step_template
from insight_fleet.process import SidecarProcess, spawn_sidecar

pytestmark = [pytest.mark.slow, pytest.mark.heavy]  # several replicas under load: about 2 minutes

ROOT = Path(__file__).resolve().parents[2]
NGINX = shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",) if os.access(p, os.X_OK)), None)
needs_nginx = pytest.mark.skipif(NGINX is None, reason="nginx not installed (Debian package `nginx`; "
                                 ".ci/run installs it)")

ROBOTS, RATE_HZ, RUN_S = 50, 10.0, 30.0
DEADLINE_S = 2.0  # per step: generous, for a loaded 2-core machine (nothing here asserts latency)
DEADLINE_SLACK_S = 1.0  # a fail-safe comes within the deadline plus the event loop's lateness
PROBABILITY_TOLERANCE = 1e-4  # batches of other sizes pad differently: the last bits may move
MAX_ATTEMPTS = 8  # sends of one step before the robot gives up (never reached when all is well)
# Fail-safe causes that only say the machine is slow (a step waited past its deadline, or a queue
# was full): tolerated anywhere, since a loaded machine may cause them. Any other unscored
# decision (UNAVAILABLE, a refusal of the state) is a failure unless a replica was killed.
LOAD_CODES = ("DEADLINE_EXCEEDED", "RESOURCE_EXHAUSTED")
OUTCOMES = {0: "success", 1: "failure", -1: "unknown"}
# Both replicas: two workers on one port each, the fleet's key, connections recycled every 2 s
# (clients reconnect and re-resolve; a new replica gets load), per-robot counters for every
# robot here, and no keep-warm re-runs (they would spend the two cores on idle workers).
REPLICA_FLAGS = ("--workers", "2", "--max-connection-age-s", "2", "--robot-label-cap", "256",
                 "--keep-warm-s", "0")


def _load_render():
    spec = importlib.util.spec_from_file_location("insight_nginx_render", ROOT / "deploy/nginx/render.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.render


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- the offline reference ----------------------------------------------------------------------


@dataclass(frozen=True)
class Reference:
    """One dataset episode: its requests, and what offline scoring of the whole episode says."""

    episode_id: str
    outcome: str
    templates: tuple[pb.StepRequest, ...]
    probability: np.ndarray  # (N,)
    help: np.ndarray  # (N,) bool: the threshold, or a decode failure
    decode_failed: np.ndarray  # (N,) bool

    @property
    def first_help(self) -> int | None:
        hits = np.flatnonzero(self.help)
        return int(hits[0]) if hits.size else None


def episode_features(episode, contract) -> list[np.ndarray]:
    """The features the sidecar computes from each replayed step's top-K payload."""
    return [features_from_topk(s.top_k_logits, contract, s.log_normalizer, s.entropy,
                               s.chosen_logit).values for s in episode.steps]


@pytest.fixture(scope="module")
def model(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped model (it reads context across steps) with its threshold moved into the
    widest gap between the dataset's logits near their median: about half of the steps ask for
    help, none close enough to the threshold for batching noise to flip it."""
    shipped = Scorer.from_checkpoint(default_model_path(), "eager")
    assert shipped.meta.model.context != "none", "the shipped model should read context across steps"
    logits = np.sort(np.concatenate([shipped.score(episode_features(e, shipped.contract)).logits
                                     for e in read_dataset(dataset).episodes]))
    lo, hi = int(len(logits) * 0.35), int(len(logits) * 0.65)
    gap = lo + int(np.argmax(np.diff(logits[lo:hi + 1])))
    assert logits[gap + 1] - logits[gap] > 1e-3
    threshold = Threshold(float(logits[gap] + logits[gap + 1]) / 2, applies_to="logit")
    weights, meta = load_checkpoint(default_model_path())
    return save_checkpoint(tmp_path_factory.mktemp("model") / "shipped-mid", weights,
                           dataclasses.replace(meta, threshold=threshold))


@pytest.fixture(scope="module")
def scorer(model: Path) -> Scorer:
    return Scorer.from_checkpoint(model, "eager")


@pytest.fixture(scope="module")
def references(dataset: Path, scorer: Scorer) -> list[Reference]:
    out = []
    for episode in read_dataset(dataset).episodes:
        feats = episode_features(episode, scorer.contract)
        scores = scorer.score(feats)
        # Each step after the first reads its episode's earlier steps: scored without them, its
        # probability moves far beyond the tolerance, so a lost context cannot pass unseen.
        alone = np.array([scorer.score([x]).probabilities[0] for x in feats])
        assert np.all(np.abs(scores.probabilities - alone)[1:] > 10 * PROBABILITY_TOLERANCE)
        failed = np.array([s.decode_failed for s in episode.steps])
        out.append(Reference(episode.episode_id, OUTCOMES[episode.outcome],
                             tuple(step_template(s) for s in episode.steps), scores.probabilities,
                             scores.help | failed, failed))
    helps = np.concatenate([r.help for r in out])
    assert 0.2 < helps.mean() < 0.8 and len({r.first_help for r in out}) > 2
    return out


# -- replicas, metrics, nginx -------------------------------------------------------------------


@pytest.fixture(scope="module")
def state_key(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("key") / "state.key"
    path.write_bytes(secrets.token_bytes(32))
    path.chmod(0o600)
    return path


@contextlib.contextmanager
def replicas(model: Path, *flag_sets: tuple[str, ...]) -> Iterator[list[SidecarProcess]]:
    """`insight serve --model MODEL` once per flag set, started side by side."""
    with contextlib.ExitStack() as stack, ThreadPoolExecutor(len(flag_sets)) as pool:
        futures = [pool.submit(stack.enter_context, spawn_sidecar(model, *flags)) for flags in flag_sets]
        yield [f.result() for f in futures]


def kill_replica(replica: SidecarProcess) -> None:
    """kill -9 of the supervisor and its workers at once, and wait until they are gone. (They
    share the test's process group, which spawn_sidecar does not give them one of their own:
    so the group's members are named one by one.)"""
    pids = [replica.proc.pid, *replica.worker_pids]
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    replica.proc.wait(10)
    end = time.monotonic() + 10
    for pid in replica.worker_pids:  # reparented: gone, or a zombie nobody has reaped yet
        while time.monotonic() < end:
            try:
                if Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] in "ZX":
                    break
            except FileNotFoundError:
                break
            time.sleep(0.01)
        else:
            raise AssertionError(f"worker {pid} survived SIGKILL")


def scrape(replica: SidecarProcess) -> list:
    url = f"http://127.0.0.1:{replica.metrics_port}/metrics"
    text = urllib.request.urlopen(url, timeout=10).read().decode()
    return [s for fam in text_string_to_metric_families(text) for s in fam.samples]


def total(samples: list, name: str, **labels: str) -> float:
    return sum(s.value for s in samples if s.name == name and labels.items() <= s.labels.items())


def robot_steps(samples: list) -> dict[str, float]:
    return {s.labels["robot"]: s.value for s in samples if s.name == "insight_robot_steps_scored_total"}


@contextlib.contextmanager
def nginx_proxy(prefix: Path, servers: list[str]) -> Iterator[str]:
    """nginx in the foreground on a free loopback port, with the shipped config rendered for
    `servers`; its pid, logs and temp paths all under `prefix`. Yields the listen address."""
    prefix.mkdir(parents=True, exist_ok=True)
    listen = f"127.0.0.1:{free_port()}"
    (prefix / "nginx.conf").write_text(_load_render()(listen, servers))
    proc = subprocess.Popen([NGINX, "-p", f"{prefix}/", "-c", "nginx.conf", "-e", "error.log",
                             "-g", "daemon off;"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 20
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", int(listen.rsplit(":", 1)[1]))) == 0:
                    break
            if proc.poll() is not None or time.monotonic() > end:
                log = (prefix / "error.log").read_text() if (prefix / "error.log").exists() else ""
                raise RuntimeError(f"nginx did not start (exit {proc.poll()}): {log[-2000:]}")
            time.sleep(0.05)
        yield listen
    finally:
        proc.terminate()  # SIGTERM: nginx's fast shutdown
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def pair(model: Path, state_key: Path) -> Iterator[list[SidecarProcess]]:
    flags = (*REPLICA_FLAGS, "--state-key-file", str(state_key))
    with replicas(model, flags, flags) as started:
        yield started


@pytest.fixture(scope="module")
def proxy(pair: list[SidecarProcess], tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    if NGINX is None:
        pytest.skip("nginx not installed (Debian package `nginx`; .ci/run installs it)")
    with nginx_proxy(tmp_path_factory.mktemp("nginx"), [r.grpc_address for r in pair]) as address:
        yield address


def round_robin(*replica_addresses: str) -> str:
    """The channel target of gRPC's static resolver over these host:port addresses."""
    return "ipv4:" + ",".join(replica_addresses)


# -- the robots ---------------------------------------------------------------------------------


@dataclass
class Sent:
    robot: str
    episode: str
    source: int  # index of the dataset episode
    index: int
    sent_s: float  # time.monotonic() at the send
    decision: HelpDecision


@dataclass
class Ended:
    robot: str
    episode: str
    source: int
    sent_s: float
    summary: pb.EpisodeSummary


@dataclass
class Fleet:
    """SDK robots (`AsyncHelpClient.decide`, one channel each) replaying dataset episodes at
    `rate_hz` on one event loop in a thread, until `stop()`; each finishes its episode first."""

    routes: dict[str, tuple[str, bool]]  # robot id -> (channel target, round_robin)
    references: list[Reference]
    rate_hz: float = RATE_HZ
    sent: list[Sent] = field(default_factory=list)
    ended: list[Ended] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    def start(self) -> Fleet:
        self._thread.start()
        assert self._ready.wait(30), "the fleet's channels did not connect"
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(60)
        assert not self._thread.is_alive(), "the robots did not finish their episodes"

    def pause_ends(self) -> None:
        """No EndEpisode in flight once this returns (until `resume_ends`)."""
        asyncio.run_coroutine_threadsafe(self._pause(), self._loop).result(30)

    def resume_ends(self) -> None:
        self._loop.call_soon_threadsafe(self._ends_open.set)

    async def _pause(self) -> None:
        self._ends_open.clear()
        while self._ends_in_flight:
            await asyncio.sleep(0.005)

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._ends_open, self._ends_in_flight = asyncio.Event(), 0
        self._ends_open.set()
        clients = []
        for target, rr in self.routes.values():
            # every robot on a connection of its own, as on its own machine; round_robin: gRPC's
            # client-side balancing of every call over the replicas
            options = [("grpc.use_local_subchannel_pool", 1)]
            if rr:
                options.append(("grpc.lb_policy_name", "round_robin"))
            client = AsyncHelpClient(target, deadline_s=DEADLINE_S, channel_options=options)
            clients.append(client)
        try:
            await asyncio.wait_for(asyncio.gather(*(c.channel.channel_ready() for c in clients)), 20)
            self._ready.set()
            t0 = time.monotonic()
            await asyncio.gather(*(self._robot(r, robot, c, t0) for r, (robot, c)
                                   in enumerate(zip(self.routes, clients))))
        except Exception as e:  # reported by the test
            self.problems.append(f"fleet: {e!r}")
            self._ready.set()
        finally:
            for c in clients:
                await c.close()

    async def _robot(self, r: int, robot: str, client: AsyncHelpClient, t0: float) -> None:
        period, n = 1.0 / self.rate_hz, len(self.routes)
        due, cycle = t0 + period * r / n, 0  # robots spread over one period
        while not self._stop.is_set():
            source = (r + cycle * n) % len(self.references)
            ref = self.references[source]
            episode = f"{ref.episode_id}-c{cycle}"
            for index, template in enumerate(ref.templates):
                for _ in range(MAX_ATTEMPTS):
                    now = time.monotonic()
                    if now < due:
                        await asyncio.sleep(due - now)
                    request = pb.StepRequest()
                    request.CopyFrom(template)
                    request.robot_id, request.episode_id = robot, episode
                    sent = time.monotonic()
                    due = max(due, sent) + period
                    decision = await client.decide(request)
                    self.sent.append(Sent(robot, episode, source, index, sent, decision))
                    if decision.scored:
                        break
                else:
                    self.problems.append(f"{robot} {episode} step {index}: never scored")
                    return
            await self._end(client, robot, episode, source, ref.outcome)
            cycle += 1

    async def _end(self, client: AsyncHelpClient, robot: str, episode: str, source: int,
                   outcome: str) -> None:
        for _ in range(MAX_ATTEMPTS):
            await self._ends_open.wait()
            self._ends_in_flight += 1
            sent = time.monotonic()
            try:
                summary = await client.end_episode(robot, episode, outcome)
            except grpc.aio.AioRpcError as e:
                self.problems.append(f"EndEpisode {robot} {episode}: {e.code().name} (retried)")
                await asyncio.sleep(0.1)
                continue
            finally:
                self._ends_in_flight -= 1
            self.ended.append(Ended(robot, episode, source, sent, summary))
            return
        self.problems.append(f"EndEpisode {robot} {episode}: never answered")


def routes(prefix: str, count: int, target: str, rr: bool) -> dict[str, tuple[str, bool]]:
    return {f"{prefix}-{i:02d}": (target, rr) for i in range(count)}


def code(decision: HelpDecision) -> str:
    return decision.error.split(":", 1)[0]


def not_load(sent: list[Sent]) -> list[Sent]:
    """The unscored decisions a slow machine does not explain."""
    return [s for s in sent if not s.decision.scored
            and not (s.decision.reason == "fail_safe" and code(s.decision) in LOAD_CODES)]


def check_decisions(fleet: Fleet, references: list[Reference], version: str) -> None:
    """Scored decisions equal offline scoring of their episodes; summaries equal its counts."""
    wrong = []
    for s in fleet.sent:
        if not s.decision.scored:
            continue
        ref, d = references[s.source], s.decision
        reason = "decode_failure" if ref.decode_failed[s.index] else "model"
        if (abs(d.probability - ref.probability[s.index]) > PROBABILITY_TOLERANCE
                or d.help != bool(ref.help[s.index]) or d.reason != reason or d.model_version != version):
            wrong.append((s.robot, s.episode, s.index, d.probability, float(ref.probability[s.index]),
                          d.help, d.reason))
    assert not wrong, f"{len(wrong)} decisions differ from offline scoring, e.g. {wrong[:3]}"
    for e in fleet.ended:
        ref, episode = references[e.source], e.summary.episode
        first = episode.first_help_step if episode.HasField("first_help_step") else None
        assert (episode.steps, episode.flags, first) == (len(ref.templates), int(ref.help.sum()),
                                                         ref.first_help), (e.robot, e.episode)
        assert pb.Outcome.Name(e.summary.outcome) == f"OUTCOME_{ref.outcome.upper()}"


# -- the tests ----------------------------------------------------------------------------------


@needs_nginx
def test_every_call_balanced_no_stickiness(pair, proxy, references, scorer) -> None:
    """50 robots at 10 Hz for 30 s: 25 through nginx, 25 on client-side round_robin."""
    a, b = pair
    before = [robot_steps(scrape(r)) for r in pair]
    fleet = Fleet({**routes("nginx", ROBOTS // 2, proxy, False),
                   **routes("rr", ROBOTS - ROBOTS // 2, round_robin(a.grpc_address, b.grpc_address), True)},
                  references).start()
    time.sleep(RUN_S)
    fleet.stop()
    assert not fleet.problems, fleet.problems[:5]
    unscored = not_load(fleet.sent)
    assert not unscored, f"{len(unscored)} unscored decisions with every replica up: {unscored[:3]}"
    assert len(fleet.sent) > ROBOTS * RATE_HZ * RUN_S * 0.5 and len(fleet.ended) > ROBOTS
    check_decisions(fleet, references, scorer.version)

    after = [scrape(r) for r in pair]
    assert all(total(s, "insight_steps_scored_total", transport="grpc") > 0 for s in after)
    steps = [robot_steps(s) for s in after]
    for robot in fleet.routes:  # every robot's episodes moved between the replicas, both patterns
        counts = [steps[i].get(robot, 0) - before[i].get(robot, 0) for i in range(2)]
        assert min(counts) > 0, (robot, counts)
    scored_there = sum(steps[i].get(robot, 0) - before[i].get(robot, 0) for i in range(2)
                       for robot in fleet.routes)
    assert sum(s.decision.scored for s in fleet.sent) <= scored_there <= len(fleet.sent)


@needs_nginx
def test_replica_kill_costs_only_the_steps_in_flight(pair, proxy, references, scorer) -> None:
    """kill -9 of one replica (supervisor and workers) in the middle of a run."""
    a, b = pair
    if a.proc.poll() is not None or b.proc.poll() is not None:
        pytest.skip("a replica is already down")
    fleet = Fleet({**routes("kn", ROBOTS // 2, proxy, False),
                   **routes("kr", ROBOTS - ROBOTS // 2, round_robin(a.grpc_address, b.grpc_address), True)},
                  references).start()
    time.sleep(6.0)
    fleet.pause_ends()  # no EndEpisode in flight while the survivor's counts are read
    kill_replica(a)
    killed_s = time.monotonic()
    survivor_at_kill = scrape(b)
    fleet.resume_ends()
    time.sleep(10.0)
    fleet.stop()

    problems = [p for p in fleet.problems if not p.endswith("(retried)")]
    assert not problems, problems[:5]
    check_decisions(fleet, references, scorer.version)  # context intact on the survivor
    for s in [s for s in fleet.sent if not s.decision.scored]:
        d = s.decision  # the steps in flight, and those sent before the robots noticed
        assert (d.reason, d.source, d.help) == ("fail_safe", "client", True), d
        assert d.latency_s <= DEADLINE_S + DEADLINE_SLACK_S, d
    for s in not_load(fleet.sent):  # the kill's: around it, none once the robots moved on
        assert killed_s - DEADLINE_S - DEADLINE_SLACK_S <= s.sent_s <= killed_s + 5.0, (s, killed_s)
    late = [s for s in fleet.sent if s.sent_s > killed_s + 5.0]
    assert {s.robot for s in late} == set(fleet.routes), "every robot goes on after the kill"

    after = [e for e in fleet.ended if e.sent_s > killed_s]
    assert after
    survivor = scrape(b)
    for name in ("insight_episodes_total", "insight_time_to_first_help_steps_count",
                 "insight_time_to_first_help_steps_sum"):
        expected = {"insight_episodes_total": len(after),
                    "insight_time_to_first_help_steps_count": sum(
                        e.summary.episode.HasField("first_help_step") for e in after),
                    # time to first help is the 1-based count of scored steps up to the flag
                    "insight_time_to_first_help_steps_sum": sum(
                        e.summary.episode.first_help_step + 1 for e in after
                        if e.summary.episode.HasField("first_help_step"))}[name]
        assert total(survivor, name) - total(survivor_at_kill, name) == expected, name


@needs_nginx
def test_a_replica_added_mid_run_takes_a_share(pair, model, state_key, references, scorer) -> None:
    """A third replica starts during the run; round_robin knows its address up front (the
    headless Service's next resolution, in Kubernetes), and it takes steps as soon as it listens.
    20 robots, not 50: the new replica's start (three processes loading torch) shares the two
    cores with the load, and 50 robots would make that start, not the test, the long part."""
    live = [r for r in pair if r.proc.poll() is None]
    port = free_port()
    target = round_robin(*(r.grpc_address for r in live), f"127.0.0.1:{port}")
    fleet = Fleet(routes("add", 20, target, True), references).start()
    try:
        time.sleep(3.0)
        flags = (*REPLICA_FLAGS, "--state-key-file", str(state_key), "--grpc-address", f"127.0.0.1:{port}")
        with spawn_sidecar(model, *flags) as third:
            assert third.grpc_port == port
            time.sleep(8.0)
            fleet.stop()
            share = robot_steps(scrape(third))
    finally:
        fleet._stop.set()
    assert not fleet.problems, fleet.problems[:5]
    assert not not_load(fleet.sent)
    check_decisions(fleet, references, scorer.version)
    taken = sum(share.get(robot, 0) for robot in fleet.routes)
    assert taken > 0, share
    assert sum(robot in share for robot in fleet.routes) >= len(fleet.routes) // 2, share


# -- Zenoh --------------------------------------------------------------------------------------


def test_zenoh_replicas_split_robots_by_key_expression(model, state_key, references, scorer) -> None:
    endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in range(2)]
    common = ("--workers", "1", "--robot-label-cap", "16", "--keep-warm-s", "0",
              "--state-key-file", str(state_key))
    chunks = ("site-a-$*", "site-b-$*")
    flag_sets = [(*common, "--zenoh-endpoint", e, "--zenoh-robots", c) for e, c in zip(endpoints, chunks)]
    with replicas(model, *flag_sets) as pair, ZenohHelpClient(endpoints, DEADLINE_S) as client:
        robots = ("site-a-1", "site-b-1")
        queues = {robot: client.replies(robot) for robot in robots}
        for robot in robots:  # both replicas' subscribers known to the robot's session
            publisher = client.session.declare_publisher(f"insight/{robot}/steps")
            end = time.monotonic() + 20
            while not publisher.matching_status.matching:
                assert time.monotonic() < end, f"no subscriber for {robot}'s steps"
                time.sleep(0.05)
            publisher.undeclare()
        time.sleep(0.5)  # and the robot's reply subscribers known to the replicas

        published = dict.fromkeys(robots, 0)
        for n, ref in enumerate(references[:3]):
            for robot in robots:
                episode = f"{ref.episode_id}-z{n}"
                for index, template in enumerate(ref.templates):
                    request = pb.StepRequest()
                    request.CopyFrom(template)
                    request.robot_id, request.episode_id = robot, episode
                    client.publish(request)
                    published[robot] += 1
                    answer = queues[robot].get(timeout=10)
                    assert answer.WhichOneof("result") == "reply", answer
                    reply = answer.reply
                    assert (reply.robot_id, reply.episode_id, reply.step_index) == (robot, episode, index)
                    assert abs(reply.probability - ref.probability[index]) <= PROBABILITY_TOLERANCE
                    assert reply.help == bool(ref.help[index])
                    assert reply.episode.steps == index + 1  # the state came back each step
        time.sleep(1.0)
        assert all(q.empty() for q in queues.values()), "a published step was answered twice"

        scraped = [scrape(r) for r in pair]
        for i, robot in enumerate(robots):  # each replica scored its own robots' steps, once
            scored = total(scraped[i], "insight_steps_scored_total", transport="zenoh_pubsub")
            assert scored == published[robot], (robot, scored)
            assert robot_steps(scraped[i]) == {robot: published[robot]}
        assert sum(total(s, "insight_steps_scored_total", transport="zenoh_pubsub")
                   for s in scraped) == sum(published.values())

        # A query is answered by exactly one replica (both declare the queryable complete).
        ref = references[0]
        for index, template in enumerate(ref.templates):
            request = pb.StepRequest()
            request.CopyFrom(template)
            request.robot_id, request.episode_id = "site-a-1", "queried"
            client.decider.prepare(request)
            got = list(client.session.get("insight/site-a-1/score", payload=request.SerializeToString(),
                                          timeout=DEADLINE_S))
            assert len(got) == 1 and got[0].ok is not None, got
            reply = pb.ZenohReply.FromString(got[0].ok.payload.to_bytes()).reply
            client.decider.episodes.learn(request, reply)
            assert abs(reply.probability - ref.probability[index]) <= PROBABILITY_TOLERANCE
        request = pb.StepRequest()
        request.CopyFrom(ref.templates[0])
        request.robot_id, request.episode_id = "site-b-1", "decided"
        decision = client.decide(request)
        assert decision.scored and abs(decision.probability - ref.probability[0]) <= PROBABILITY_TOLERANCE
        queries = len(ref.templates) + 1
        assert sum(total(scrape(r), "insight_steps_scored_total", transport="zenoh_query")
                   for r in pair) == queries
