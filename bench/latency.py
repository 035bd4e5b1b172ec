"""Round-trip latency of the sidecar at 64 action tokens, at a 10 Hz step rate, open loop.

    python bench/latency.py [--quick] [--engines v1,v2] [--steps 300] [--rate-hz 10]

For each engine (base: the engine before issue 29 from a checkout, `git worktree add /tmp/base29
0adb55b`; v1: the engine before the serving-engine rewrite, `git worktree add /tmp/v1 d1b54d3`;
v2: this one, default workers) starts `insight serve` as its own process on free
loopback ports with a random-init paper-sized strong model (seeded; no shipped model is
needed), then for each transport sends one step every 1/rate seconds on a fixed schedule (open
loop: a slow reply does not delay the next send) and records the client-side round trip: gRPC
unary, gRPC bidirectional stream, Zenoh query. Each step is the exact top-K payload (69
generated tokens = 64 action tokens + the 3 + 2 trimmed, K = 30). In the same run and on the
same schedule it times the in-process costs: model forward alone (the eager baseline), the
robot's request encoding (done before each round trip's clock starts), features + model, the
whole scoring core without a transport, and the floor: the same client stream against a bare
Python gRPC echo server.

Issue 29's latency target, per engine (`target`): gRPC stream p50 at most the echo's p50 + the
compiled model's in-process forward p50 at this cadence (`compiled_forward`, the runtime `insight
serve` runs) + 0.3 ms; p99 and p99.9 beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from prometheus_client import CollectorRegistry

from insight_client.grpc_client import HelpClient
from insight_client.payload import top_k_request
from insight_client.zenoh_client import ZenohHelpClient
from insight_core.checkpoint import CheckpointMeta, save_checkpoint
from insight_core.contract import DEFAULT_CONTRACT
from insight_core.features import features_from_topk
from insight_core.models import ModelConfig, build_model
from insight_core.scoring import Scorer
from insight_fleet.process import machine_ticks, spawn_sidecar
from insight_server.model_holder import ModelHolder
from insight_server.payload import StepInput
from insight_server.prometheus import Metrics
from insight_server.service import ScoringCore

ACTION_TOKENS = 64
T_RAW = ACTION_TOKENS + DEFAULT_CONTRACT.head_trim + DEFAULT_CONTRACT.tail_trim
K = DEFAULT_CONTRACT.top_k
WARMUP = 20
ENGINE_FLAGS = {"v2-1": ["--workers", "1"],  # v2 as one process: no hop between workers
                "v2-1-cold": ["--workers", "1", "--keep-warm-s", "0"]}  # and without keep-warm


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def payload(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    logits = -np.sort(-rng.normal(3.0, 2.5, (T_RAW, K)), axis=1).astype(np.float32)  # (T_raw, K)
    lse = (logits[:, 0] + rng.uniform(0.2, 2.0, T_RAW)).astype(np.float32)  # (T_raw,)
    ent = rng.uniform(0.1, 3.0, T_RAW).astype(np.float32)  # (T_raw,)
    return logits, lse, ent


def summarize(seconds: list[float]) -> dict:
    a = np.asarray(seconds) * 1e3
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "p99_9_ms": float(np.percentile(a, 99.9)), "mean_ms": float(a.mean()), "max_ms": float(a.max())}


def scheduled(fn, n: int, rate_hz: float) -> list:
    """Call fn(i) at t0 + i / rate (open loop); returns (seconds, result) of the measured calls."""
    out = []
    t0 = time.perf_counter() + 0.05
    for i in range(n + WARMUP):
        due = t0 + i / rate_hz
        while (now := time.perf_counter()) < due:
            time.sleep(min(due - now, 0.01))
        start = time.perf_counter()
        result = fn(i)
        if i >= WARMUP:
            out.append((time.perf_counter() - start, result))
    return out


def open_loop(send, n: int, rate_hz: float) -> tuple[list[float], list[float]]:
    """Round trips and the replies' server-side times (s) of send(i) on the schedule."""
    calls = scheduled(send, n, rate_hz)
    return [dt for dt, _ in calls], [reply.server_seconds for _, reply in calls]


def request(steps: list, i: int, episode: str):
    """Step i's StepRequest: the exact top-K payload a robot sends; one robot per transport."""
    lg, lse, ent = steps[i % len(steps)]
    return top_k_request(lg, lse, ent, f"bench-{episode}", episode, i)


def _echo_server(port_q) -> None:
    """A grpc.aio server whose stream answers each message with a reply-sized message at once."""
    import asyncio

    import grpc

    async def serve() -> None:
        async def echo(requests, context):
            async for _ in requests:
                yield bytes(120)  # about a StepReply's size
        server = grpc.aio.server()
        server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(
            "bench.Echo", {"Stream": grpc.stream_stream_rpc_method_handler(echo)}),))
        port_q.put(server.add_insecure_port("127.0.0.1:0"))
        await server.start()
        await server.wait_for_termination()
    asyncio.run(serve())


def transport_floor(steps: list, n: int, rate_hz: float) -> dict:
    """The same client stream against a bare Python gRPC echo server (no scoring): the round trip
    that Python gRPC itself costs on this machine at this cadence, the floor under every engine."""
    import multiprocessing

    import grpc

    port_q = multiprocessing.Queue()
    proc = multiprocessing.Process(target=_echo_server, args=(port_q,), daemon=True)
    proc.start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port_q.get(timeout=30)}") as ch:
            payloads = [request(steps, i, "floor").SerializeToString() for i in range(n + WARMUP)]
            q: queue.Queue = queue.Queue()
            replies = ch.stream_stream("/bench.Echo/Stream")(iter(q.get, None))
            calls = scheduled(lambda i: (q.put(payloads[i]), next(replies)), n, rate_hz)
            q.put(None)
        return summarize([dt for dt, _ in calls])
    finally:
        proc.terminate()
        proc.join()


def in_process(scorer: Scorer, compiled: Scorer, steps: list, n: int, rate_hz: float) -> dict:
    """The same schedule in this process, no transport, each cost measured on its own: model
    forward alone (eager, and `compiled`: the runtime the sidecar serves), features + model, and
    the whole scoring core (validation, features, batcher, model, session, metrics)."""
    core = ScoringCore(ModelHolder(scorer, None, Metrics(CollectorRegistry())),
                       Metrics(CollectorRegistry()))
    feats = [features_from_topk(lg, scorer.contract, lse, ent).values for lg, lse, ent in steps]

    def full(i: int) -> None:
        lg, lse, ent = steps[i % len(steps)]
        scorer.step_logits([features_from_topk(lg, scorer.contract, lse, ent).values])

    state = {"bytes": b""}  # the previous reply's episode state: the core keeps none itself

    def whole_core(i: int) -> None:
        lg, lse, ent = steps[i % len(steps)]
        arrays = {"logits": lg, "log_normalizer": lse, "entropy": ent}
        result = core.score_step(StepInput("bench", "local", i, "", False, "top_k", arrays,
                                           episode_state=state["bytes"]), "local", time.perf_counter())
        state["bytes"] = result.episode_state

    try:
        runs = {"model_forward": lambda i: scorer.step_logits([feats[i % len(feats)]]),
                "compiled_forward": lambda i: compiled.step_logits([feats[i % len(feats)]]),
                "client_encode": lambda i: request(steps, i, "encode"),
                "features_and_model": full, "scoring_core": whole_core}
        return {k: summarize([dt for dt, _ in scheduled(fn, n, rate_hz)]) for k, fn in runs.items()}
    finally:
        core.close()


def transports(sidecar, zenoh_port: int, steps: list, n: int, rate_hz: float) -> dict:
    """Round trips (and the replies' server-side times) of the three transports, one after the other."""
    results = {}
    def requests(episode: str) -> list:  # built before the clock starts (client_encode times it)
        return [request(steps, i, episode) for i in range(n + WARMUP)]

    with HelpClient(sidecar.grpc_address, deadline_s=2.0) as gc:
        unary = requests("unary")
        results["grpc_unary"] = open_loop(lambda i: gc.score(unary[i]), n, rate_hz)
        q: queue.Queue = queue.Queue()
        replies = gc.stream(iter(q.get, None))
        stream = requests("stream")
        results["grpc_stream"] = open_loop(lambda i: (q.put(stream[i]), next(replies))[1], n, rate_hz)
        q.put(None)
        with ZenohHelpClient(f"tcp/127.0.0.1:{zenoh_port}", deadline_s=2.0) as zc:
            zc.wait_ready(10)
            zen = requests("zenoh")
            results["zenoh_query"] = open_loop(lambda i: zc.score(zen[i]), n, rate_hz)
    return {"round_trip": {k: summarize(v[0]) for k, v in results.items()},
            "server_side": {k: summarize(v[1]) for k, v in results.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="measured steps per transport")
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "latency.json"))
    ap.add_argument("--torch-threads", type=int, default=1, help="for the server and in-process alike")
    ap.add_argument("--engines", default="base,v2,v2-1",
                    help="base: the engine before issue 29 (--base-tree); v1: the engine before the "
                         "serving-engine rewrite (--v1-tree); v2: default workers; "
                         "v2-1: --workers 1; v2-1-cold: --workers 1 --keep-warm-s 0")
    ap.add_argument("--base-tree", default="/tmp/base29", help="checkout of the engine before issue 29 "
                    "(0adb55b)")
    ap.add_argument("--v1-tree", default="/tmp/v1", help="checkout of the previous engine (d1b54d3)")
    ap.add_argument("--quick", action="store_true", help="100 steps per transport")
    args = ap.parse_args()
    if args.quick:
        args.steps = 100
    torch.set_num_threads(args.torch_threads)
    load_before = os.getloadavg()[0]  # other work on the machine skews everything below
    ticks0 = machine_ticks()
    rng = np.random.default_rng(0)
    steps = [payload(rng) for _ in range(32)]
    engines = {}
    with tempfile.TemporaryDirectory() as tmp:
        torch.manual_seed(0)
        config = ModelConfig()
        ckpt = save_checkpoint(Path(tmp) / "ckpt", build_model(config), CheckpointMeta(config))
        scorer = Scorer.from_checkpoint(ckpt)
        for engine in args.engines.split(","):
            zenoh_port = free_port()
            flags = ["--zenoh-endpoint", f"tcp/127.0.0.1:{zenoh_port}", "--drain-s", "0",
                     "--torch-threads", str(args.torch_threads)]
            flags += ENGINE_FLAGS.get(engine, [])
            tree = {"v1": args.v1_tree, "base": args.base_tree}.get(engine)
            with spawn_sidecar(ckpt, *flags, v1_tree=tree) as sc:
                engines[engine] = {"startup_s": sc.started_s,
                                   **transports(sc, zenoh_port, steps, args.steps, args.rate_hz)}
        compiled = Scorer.from_checkpoint(ckpt, runtime="compiled")
        local = in_process(scorer, compiled, steps, args.steps, args.rate_hz)
        local["grpc_echo_stream_round_trip"] = transport_floor(steps, args.steps, args.rate_hz)
    steal, ticks = (b - a for a, b in zip(ticks0, machine_ticks(), strict=True))
    forward = local["model_forward"]["p50_ms"]
    echo, fwd = local["grpc_echo_stream_round_trip"]["p50_ms"], local["compiled_forward"]["p50_ms"]
    for e in engines.values():
        stream, bound = e["round_trip"]["grpc_stream"], echo + fwd + 0.3
        e["target"] = {"stream_p50_ms": stream["p50_ms"], "stream_p99_ms": stream["p99_ms"],
                       "stream_p99_9_ms": stream["p99_9_ms"], "echo_p50_ms": echo,
                       "compiled_forward_p50_ms": fwd, "bound_ms": bound,
                       "over_bound_ms": stream["p50_ms"] - bound, "met": stream["p50_ms"] <= bound}
        e["stream_p50_x_eager_forward"] = e["round_trip"]["grpc_stream"]["p50_ms"] / forward
        stream = e["round_trip"]["grpc_stream"]["p50_ms"]
        e["p50_x_stream"] = {k: v["p50_ms"] / stream for k, v in e["round_trip"].items()}
    doc = {
        "what": f"round trip at {args.rate_hz:g} Hz open loop, exact top-K payload, "
                f"{ACTION_TOKENS} action tokens ({T_RAW} generated), K={K}, strong model "
                "(285,697 parameters, random init), server in its own process on loopback; base = the "
                "engine before issue 29 (0adb55b), v1 = the engine before the serving-engine rewrite "
                "(d1b54d3), v2 = this one (default workers), v2-1 = this one with --workers 1, "
                "measured in this run",
        "command": " ".join(["python", "bench/latency.py", *sys.argv[1:]]),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
                    "load_average_1m_before": load_before,
                    "host_steal_share": steal / max(ticks, 1)},  # the VM's host's other guests
        "engines": engines,
        "in_process": local,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    for engine, e in engines.items():
        for name, s in e["round_trip"].items():
            print(f"{engine} {name:12s} round trip p50 {s['p50_ms']:.3f} ms  p99 {s['p99_ms']:.3f} ms  "
                  f"p99.9 {s['p99_9_ms']:.3f} ms")
    for name, s in local.items():
        print(f"{name:18s} in-process p50 {s['p50_ms']:.3f} ms  p99 {s['p99_ms']:.3f} ms")
    for engine, e in engines.items():
        t = e["target"]
        print(f"{engine}: stream p50 {t['stream_p50_ms']:.3f} ms against the bound {t['bound_ms']:.3f} ms "
              f"(echo {t['echo_p50_ms']:.3f} + compiled forward {t['compiled_forward_p50_ms']:.3f} + 0.3): "
              f"{'met' if t['met'] else 'not met'}")


if __name__ == "__main__":
    main()
