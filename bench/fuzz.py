"""Fuzz every transport of the sidecar and count what comes back, per status.

    python bench/fuzz.py [--requests 10000] [--seed 0] [--out bench/results/fuzz.json]

Serves a random-init strong model (seeded) in this process behind the real gRPC server
(`build_grpc_server`, public RPCs only), the Zenoh bridge (explicit tcp/127.0.0.1 endpoint,
scouting off) and the openpi websocket server (`PolicyServer` + `HelpGatedPolicy` over a real
`HelpClient`), then sends each: random byte strings, mutated valid requests (bit flips,
truncation, insertion, splices) and structured requests with hostile values (NaN, inf, 1e20,
huge shapes, bad ids and keys). It reports, per transport and method, the count of each status,
and the checks: no INTERNAL, every refusal counted in insight_requests_rejected_total, no reply
that is OK with help=False and a non-finite score, no hang (a call past its 5 s deadline), the
server healthy afterwards, and the process's resident memory after warm-up and at the end.
The same harness (smaller counts) runs in CI: tests/server/test_security_fuzz.py.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from insight_client.payload import features_request, float_array, top_k_only_request, top_k_request
from insight_client.proto.insight.v1 import help_pb2 as pb

HELP = "/insight.v1.HelpService/"
ADMIN = "/insight.v1.AdminService/"
UNARY = ("ScoreStep", "StartEpisode", "EndEpisode", "GetModelInfo")
HOSTILE = (0.0, -0.0, 1.0, -1.0, 1e-45, 1e4, -1e4, 1e20, -1e20, 3e38, -3e38, math.nan, math.inf,
           -math.inf)
ODD_IDS = ("", "r", "a/b", "*", "**", "$*", "x" * 129, "é", "r\x00", "../r", "robot-1")
DEADLINE_S = 5.0


def rss_bytes() -> int:
    """Resident set size of this process (Linux /proc)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


# --- inputs ---------------------------------------------------------------------------------------

def seeds() -> dict[str, list[bytes]]:
    """Valid serialized requests per method: what the mutator starts from."""
    rng = np.random.default_rng(0)
    z = -np.sort(-rng.normal(0, 3, (9, 30)), axis=1)
    steps = [features_request(np.abs(rng.normal(0.5, 0.2, (8, 4))) * [1, 1, 1, -1], "r", "e", 0),
             top_k_request(z, z[:, 0] + 1.0, np.full(9, 1.5), "r", "e", 0, task="reach"),
             top_k_only_request(z, "r", "e", 0, chosen_logit=z[:, 1])]
    return {"ScoreStep": [s.SerializeToString() for s in steps],
            "StartEpisode": [pb.StartEpisodeRequest(robot_id="r", episode_id="e",
                                                    task="t").SerializeToString()],
            "EndEpisode": [pb.EndEpisodeRequest(robot_id="r", episode_id="e",
                                                outcome=pb.OUTCOME_SUCCESS).SerializeToString()],
            "GetModelInfo": [b""], "ReloadModel": [b""]}


def mutate(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 8))):
        op = int(rng.integers(0, 4))
        if op == 0 and b:  # flip a byte
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
        elif op == 1 and b:  # truncate
            del b[int(rng.integers(0, len(b))):]
        elif op == 2:  # insert random bytes
            at = int(rng.integers(0, len(b) + 1))
            b[at:at] = rng.integers(0, 256, int(rng.integers(1, 16)), dtype=np.uint8).tobytes()
        elif b:  # splice a copy of a slice
            i, j = sorted(int(x) for x in rng.integers(0, len(b) + 1, 2))
            b[j:j] = b[i:j]
    return bytes(b)


def hostile_step(rng: np.random.Generator) -> pb.StepRequest:
    """A well-formed StepRequest whose content is hostile: odd ids, values, shapes and dtypes."""
    pick = lambda xs: xs[int(rng.integers(0, len(xs)))]  # noqa: E731
    t, k = int(rng.integers(0, 12)), pick((1, 5, 30, 31))
    vals = lambda *shape: np.where(rng.random(shape) < 0.3, rng.choice(HOSTILE, shape),  # noqa: E731
                                   rng.normal(0, 5, shape))
    form = int(rng.integers(0, 4))
    rid = pick(ODD_IDS) if rng.random() < 0.3 else "r"
    eid = pick(ODD_IDS) if rng.random() < 0.3 else f"e{int(rng.integers(0, 2**62))}"
    if form == 0:
        req = features_request(vals(t, 4), rid, eid, 0)
    elif form == 1:
        z = -np.sort(-vals(t, k), axis=1)
        chosen = vals(t) if rng.random() < 0.5 else None
        req = top_k_request(z, vals(t), vals(t), rid, eid, 0, chosen_logit=chosen)
    elif form == 2:
        req = top_k_only_request(-np.sort(-vals(t, k), axis=1), rid, eid, 0)
    else:  # a declared shape that lies, or a huge rank
        req = pb.StepRequest(robot_id=rid, episode_id=eid)
        arr = float_array(vals(t, 4))
        arr.shape[:] = pick(([t, 5], [1] * int(rng.integers(3, 5000)), [2**31, 2**31], []))
        arr.dtype = pick((pb.DTYPE_FLOAT32, 0, 99))
        req.features.values.CopyFrom(arr)
    req.step_index = int(rng.integers(0, 3))
    if rng.random() < 0.2:  # a forged, truncated or oversized episode state
        req.episode_state = rng.integers(0, 256, int(rng.integers(0, 400)), dtype=np.uint8).tobytes()
    req.decode_failed = bool(rng.random() < 0.1)
    if rng.random() < 0.05:
        req.task = "t" * int(rng.integers(4000, 5000))
    return req


def payload(rng: np.random.Generator, method: str, corpus: dict[str, list[bytes]]) -> bytes:
    """One fuzz input for `method`: random bytes, a mutated seed, or (steps) a hostile request."""
    kind = rng.random()
    if kind < 0.3:
        return rng.integers(0, 256, int(rng.geometric(1 / 200)), dtype=np.uint8).tobytes()
    if kind < 0.8 or method != "ScoreStep":
        seed = corpus[method][int(rng.integers(0, len(corpus[method])))]
        if method == "ScoreStep":  # a fresh episode, so that unmutated seeds are scored
            req = pb.StepRequest.FromString(seed)
            req.episode_id = f"e{int(rng.integers(0, 2**62))}"
            seed = req.SerializeToString()
        return mutate(rng, seed) if rng.random() < 0.7 else seed
    return hostile_step(rng).SerializeToString()


# --- checks ---------------------------------------------------------------------------------------

def fail_open(reply: pb.StepReply) -> bool:
    """The invariant's violation: OK with help=False and a non-finite score."""
    return not reply.help and not (math.isfinite(reply.probability) and math.isfinite(reply.logit))


class Tally:
    """Counts per (transport, method) of each status, and the invariant's checks."""

    def __init__(self) -> None:
        self.statuses: dict[str, Counter] = {}
        self.sent: Counter = Counter()
        self.fail_open = 0
        self.hangs = 0
        self.harness_errors: Counter = Counter()

    def add(self, where: str, status: str) -> None:
        self.sent[where] += 1
        self.statuses.setdefault(where, Counter())[status] += 1
        if status == "HANG":
            self.hangs += 1

    def refused(self, prefix: str) -> int:
        """Statuses that are refusals the server counts (everything but OK) under `prefix`."""
        return sum(n for w, c in self.statuses.items() if w.startswith(prefix)
                   for s, n in c.items() if s not in ("OK", "HANG"))

    def as_dict(self) -> dict:
        return {"sent": dict(self.sent), "statuses": {w: dict(c) for w, c in self.statuses.items()},
                "ok_with_help_false_and_non_finite_score": self.fail_open, "hangs": self.hangs,
                "internal": sum(c.get("INTERNAL", 0) for c in self.statuses.values()),
                "harness_errors": dict(self.harness_errors)}


# --- transports -----------------------------------------------------------------------------------

async def fuzz_grpc(address: str, counts: dict[str, int], rng: np.random.Generator, tally: Tally,
                    concurrency: int = 32, on_batch: Callable[[], None] | None = None) -> None:
    """Raw bytes to each method (`counts`: method -> number of inputs) over a grpc.aio channel."""
    import grpc
    import grpc.aio

    corpus = seeds()
    async with grpc.aio.insecure_channel(address) as ch:
        async def one(method: str, data: bytes) -> None:
            where = f"grpc/{method}"
            service = ADMIN if method == "ReloadModel" else HELP
            try:
                if method == "StreamSteps":
                    call = ch.stream_stream(service + method)(iter([data]), timeout=DEADLINE_S)
                    raw = [r async for r in call]
                else:
                    # a reload loads and warms a model: HelpClient.reload_model allows it 30 s
                    timeout = 30.0 if method == "ReloadModel" else DEADLINE_S
                    raw = [await ch.unary_unary(service + method)(data, timeout=timeout)]
                if method in ("ScoreStep", "StreamSteps"):
                    tally.fail_open += sum(fail_open(pb.StepReply.FromString(r)) for r in raw)
                tally.add(where, "OK")
            except grpc.aio.AioRpcError as e:
                tally.add(where, "HANG" if e.code() == grpc.StatusCode.DEADLINE_EXCEEDED else e.code().name)

        for method, n in counts.items():
            src = "ScoreStep" if method == "StreamSteps" else method
            for start in range(0, n, concurrency):
                await asyncio.gather(*(one(method, payload(rng, src, corpus))
                                       for _ in range(min(concurrency, n - start))))
                if on_batch is not None:
                    on_batch()


ZENOH_KEYS = ("insight/{r}/score", "insight/**", "insight/*/score", "insight/{r}/score/x",
              "insight/r$*/score")


def fuzz_zenoh(endpoint: str, n: int, rng: np.random.Generator, tally: Tally) -> None:
    """Queries with fuzzed payloads, on the score key and on odd keys."""
    import zenoh

    from insight_client.zenoh_client import ZenohHelpClient

    corpus = seeds()
    with ZenohHelpClient(endpoint, deadline_s=DEADLINE_S) as z:
        z.wait_ready(10.0)
        for _ in range(n):
            data = payload(rng, "ScoreStep", corpus)
            key = ZENOH_KEYS[0] if rng.random() < 0.9 else ZENOH_KEYS[int(rng.integers(1, len(ZENOH_KEYS)))]
            key = key.format(r="r")
            # no consolidation: on `insight/**` the health answer has the same key as the error
            answers = list(z.session.get(key, payload=data, timeout=DEADLINE_S,
                                         consolidation=zenoh.ConsolidationMode.NONE))
            oks = [r.ok.payload.to_bytes() for r in answers if r.ok is not None]
            if not oks:
                # no queryable matches (e.g. insight/r/score/x): nothing answers, by design
                tally.add("zenoh/query", "NO_MATCH" if "/x" in key else "HANG")
                continue
            for raw in oks:
                if raw in (b"SERVING", b"NOT_SERVING"):  # insight/** also reaches the health queryable
                    continue
                reply = pb.ZenohReply.FromString(raw)
                if reply.WhichOneof("result") == "error":
                    tally.add("zenoh/query", reply.error.code)
                else:
                    tally.fail_open += fail_open(reply.reply)
                    tally.add("zenoh/query", "OK")


def openpi_frame(rng: np.random.Generator) -> bytes | str:
    """A websocket frame: random bytes, text, or a msgpack observation with fuzzed token arrays."""
    from insight_client.openpi.msgpack import packb

    kind = rng.random()
    if kind < 0.2:
        return rng.integers(0, 256, int(rng.geometric(1 / 100)), dtype=np.uint8).tobytes()
    if kind < 0.3:
        return "text frame"
    step = hostile_step(rng) if rng.random() < 0.5 else None
    obs: dict = {"state": np.zeros(4, np.float32)}
    if step is not None and step.WhichOneof("payload") == "top_k":
        from insight_server.wire import decode_array

        try:
            obs["insight_top_k"] = decode_array(step.top_k.logits, "l", 2)
            obs["insight_log_normalizer"] = decode_array(step.top_k.log_normalizer, "n", 1)
            obs["insight_entropy"] = decode_array(step.top_k.entropy, "e", 1)
        except ValueError:
            pass
    else:  # the release's openpi contract: plausible values, some of them hostile
        t = int(rng.integers(1, 40))
        plausible = {"au": rng.gamma(2.0, 0.5, t), "eu": rng.uniform(0.05, 1.0, t),
                     "entropy": rng.gamma(2.0, 0.7, t), "perplexity": -rng.gamma(1.5, 0.8, t)}
        hostile = rng.random() < 0.5
        for name, v in plausible.items():
            bad = rng.random(t) < (0.2 if hostile else 0.0)
            obs[name] = np.where(bad, rng.choice(HOSTILE, t), v).astype(np.float32)
    if rng.random() < 0.3:
        obs["insight_episode_id"] = ODD_IDS[int(rng.integers(0, len(ODD_IDS)))]
    if rng.random() < 0.1:
        obs["decode_failed"] = True
    return packb(obs)


class EchoTokens:
    """A policy stand-in (named as such: no model): returns zero actions and the observation's
    token arrays, so the fuzzed arrays reach the sidecar through HelpGatedPolicy."""

    metadata = {"policy": "fuzz-echo", "action_horizon": 2}
    KEYS = ("au", "eu", "entropy", "perplexity", "insight_top_k", "insight_log_normalizer",
            "insight_entropy", "decode_failed")

    def infer(self, obs: dict) -> dict:
        return {"actions": np.zeros((2, 4), np.float32), **{k: obs[k] for k in self.KEYS if k in obs}}


def fuzz_openpi(port: int, n: int, rng: np.random.Generator, tally: Tally) -> None:
    """Frames over websocket connections; a connection closed by an error is reopened."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from insight_client.openpi.msgpack import unpackb

    sent = 0
    while sent < n:
        url = f"ws://127.0.0.1:{port}"
        with connect(url, compression=None, max_size=None, open_timeout=DEADLINE_S) as ws:
            ws.recv(timeout=DEADLINE_S)  # metadata
            while sent < n:
                sent += 1
                try:
                    ws.send(openpi_frame(rng))
                    answer = ws.recv(timeout=DEADLINE_S)
                except TimeoutError:
                    tally.add("openpi/frame", "HANG")
                    break
                except ConnectionClosed as e:
                    tally.add("openpi/frame", f"closed_{e.rcvd.code if e.rcvd else 'none'}")
                    break
                if isinstance(answer, str):  # the error frame; the server closes with 1011 next
                    tally.add("openpi/frame", "error_frame")
                    break
                reply = unpackb(answer)
                if not reply["insight_help"] and not math.isfinite(reply["insight_probability"]):
                    tally.fail_open += 1
                tally.add("openpi/frame", "reply")


# --- the in-process sidecar -------------------------------------------------------------------------

class Sidecar:
    """Scoring core + gRPC server + Zenoh bridge + openpi server in this process."""

    def __init__(self, folder: Path, seed: int = 0):
        import socket

        import torch
        from prometheus_client import CollectorRegistry

        from insight_client.grpc_client import HelpClient
        from insight_client.openpi.policy import HelpGatedPolicy
        from insight_client.openpi.server import PolicyServer
        from insight_core.checkpoint import CheckpointMeta, save_checkpoint
        from insight_core.models import ModelConfig, build_model
        from insight_core.scoring import Scorer
        from insight_server.config import GrpcOptions
        from insight_server.grpc_server import build_grpc_server
        from insight_server.model_holder import ModelHolder
        from insight_server.prometheus import Metrics
        from insight_server.service import ScoringCore
        from insight_server.zenoh_bridge import ZenohBridge

        torch.manual_seed(seed)
        model = build_model(ModelConfig()).eval()
        path = save_checkpoint(folder / "model", model, CheckpointMeta(ModelConfig()))
        self.registry = CollectorRegistry()
        metrics = Metrics(self.registry)
        self.core = ScoringCore(ModelHolder(Scorer.from_checkpoint(path), path, metrics), metrics)
        self.grpc, port = build_grpc_server(self.core, GrpcOptions(address="127.0.0.1:0"))
        self.address = f"127.0.0.1:{port}"
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            zport = s.getsockname()[1]
        self.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
        self.zenoh = ZenohBridge(self.core, [self.zenoh_endpoint])
        self.client = HelpClient(self.address, deadline_s=DEADLINE_S)
        gated = HelpGatedPolicy(EchoTokens(), self.client, robot_id="fuzz")
        self._openpi = PolicyServer(gated, "127.0.0.1", 0)
        self._openpi_ctx = self._openpi.running()
        self.openpi_port = self._openpi_ctx.__enter__()

    def rejected(self) -> float:
        return sum(s.value for m in self.registry.collect() if m.name == "insight_requests_rejected"
                   for s in m.samples if s.name.endswith("_total"))

    def healthy(self) -> bool:
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        stub = health_pb2_grpc.HealthStub(self.client.channel)
        health = stub.Check(health_pb2.HealthCheckRequest(), timeout=5)
        step = features_request(np.tile([[0.5, 0.5, 1.0, -0.5]], (8, 1)), "after", f"e{time.time_ns()}", 0)
        reply = self.client.score(step)
        return health.status == health_pb2.HealthCheckResponse.SERVING and math.isfinite(reply.logit)

    def close(self) -> None:
        self._openpi_ctx.__exit__(None, None, None)
        self.client.close()
        self.zenoh.stop()
        self.grpc.stop(0.5)
        self.core.close()


def run(requests: int, seed: int, reload_requests: int) -> dict:
    rng = np.random.default_rng(seed)
    tally = Tally()
    with tempfile.TemporaryDirectory() as tmp:
        side = Sidecar(Path(tmp))
        try:
            counts = {m: requests for m in (*UNARY, "StreamSteps")} | {"ReloadModel": reload_requests}
            rss: list[int] = []
            t0 = time.perf_counter()
            rejected0 = side.rejected()
            # warm-up (not counted): every method, reloads included (their threads' allocator
            # arenas are the biggest one-time growth), so that what follows measures the plateau
            warm = {m: min(500 if m != "ReloadModel" else 32, n) for m, n in counts.items()}
            asyncio.run(fuzz_grpc(side.address, warm, rng, Tally()))  # warm-up, not counted
            rejected0 = side.rejected()
            rss_warm = rss_bytes()
            asyncio.run(fuzz_grpc(side.address, counts, rng, tally, on_batch=lambda: rss.append(rss_bytes())))
            grpc_refusals = side.rejected() - rejected0
            rss_grpc = rss_bytes()
            t_grpc = time.perf_counter() - t0
            before = side.rejected()
            fuzz_zenoh(side.zenoh_endpoint, max(1, requests // 5), rng, tally)
            zenoh_refusals = side.rejected() - before
            fuzz_openpi(side.openpi_port, max(1, requests // 10), rng, tally)
            out = tally.as_dict()
            out.update(
                grpc_refused_statuses=tally.refused("grpc/"), grpc_rejected_counted=grpc_refusals,
                zenoh_refused_statuses=tally.refused("zenoh/") - tally.statuses.get("zenoh/query", {}).get(
                    "NO_MATCH", 0),
                zenoh_rejected_counted=zenoh_refusals,
                openpi_rejected_by_server=dict(side._openpi.rejected),
                healthy_after=side.healthy(), grpc_seconds=round(t_grpc, 1),
                grpc_requests=sum(counts.values()),
                rss_after_warmup_mb=round(rss_warm / 2**20, 1), rss_after_grpc_mb=round(rss_grpc / 2**20, 1),
                rss_max_during_grpc_mb=round(max(rss or [rss_warm]) / 2**20, 1),
                rss_end_mb=round(rss_bytes() / 2**20, 1))
            out["rss_growth_over_grpc_pct"] = round(100 * (rss_grpc / rss_warm - 1), 1)
            return out
        finally:
            side.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--requests", type=int, default=10_000,
                   help="inputs per gRPC method (Zenoh: 1/5 of it, openpi: 1/10)")
    p.add_argument("--reload-requests", type=int, default=200, help="inputs to AdminService.ReloadModel "
                   "(each decodable one reloads the model from disk)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "fuzz.json"))
    a = p.parse_args(argv)
    result = {"command": " ".join(["python", "bench/fuzz.py", *(argv if argv is not None else sys.argv[1:])]),
              "requests_per_method": a.requests, "seed": a.seed, **run(a.requests, a.seed, a.reload_requests)}
    Path(a.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    ok = (result["internal"] == 0 and result["hangs"] == 0 and result["healthy_after"]
          and result["ok_with_help_false_and_non_finite_score"] == 0
          and result["grpc_rejected_counted"] == result["grpc_refused_statuses"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
