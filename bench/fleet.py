"""Fleet benchmark: the old engine (v1, the previous commit's sidecar) beside the new one (v2),
in one run, against the same model and data.

    python bench/fleet.py [--quick] [--engines v1,v2] [--v1-tree /tmp/v1] [--out bench/results/fleet.json]
    python bench/fleet.py --quick --engines v2,v2-width --width-model CKPT   # another model, same run

For each engine: startup time (process start to "sidecar serving"), resident memory (parent and
workers) after warm-up and after the runs, the fleet simulator (control-loop robots, 10 Hz, unary
gRPC) at each `--robots` count, closed-loop throughput (`--throughput-robots` robots on streams
sending as fast as their replies come), and 1,000 idle StreamSteps calls with health and
ScoreStep timed beside them. During the throughput run it also reads the sidecar's own CPU time
(parent and workers, /proc) per scored step: the load generator shares the two cores, so the
steps/s two free cores could carry is given as a projection beside the measured rate. The
in-process baselines of this run: the eager model's batch-1
forward (p50/p99 at 10 Hz and back to back) and a single-threaded batch-1 scoring loop (steps/s).
The floor of this run: the same closed loop against a HelpService that only parses each request
and builds a reply (grpc.aio + protobuf, no scoring), with its CPU per step: what any engine on
Python gRPC pays before it scores anything.

The per-step cost targets (issue 29), per engine, each beside its floor of this run (`targets`):
- throughput: the sidecar's CPU per scored step in the closed loop over (the floor's CPU per
  message + the model's CPU per step at the mean batch the engine served, timed in this process
  on the same runtime, one thread), at most 1.5;
- 200 robots at 10 Hz: offered at least 99 % of 2,000 steps/s, 0 errors, p99 at most 50 ms;
- memory: each worker's resident memory after the 200-robot run over after warm-up, at most 1.10.

base runs from a checkout of the engine before issue 29: `git worktree add /tmp/base29 0adb55b`;
v1 from one of the engine before the serving-engine rewrite: `git worktree add /tmp/v1 d1b54d3`. Sidecar and
fleet share the machine's cores (nothing pinned): numbers taken while other work runs are noisy.
Without `--data` the fixture `synthetic_replay_dataset` (64 action tokens per step, recorded
top-K payloads) is replayed.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc
import grpc.aio
import numpy as np
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc

from insight_client.payload import features_request
from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc
from insight_core.checkpoint import CheckpointMeta, save_checkpoint
from insight_core.context import StepContext
from insight_core.default_model import default_model_path
from insight_core.models import ModelConfig, build_model
from insight_core.research.datasets import write_dataset
from insight_core.research.synthetic import synthetic_replay_dataset
from insight_core.scoring import Scorer
from insight_fleet.process import cpu_seconds, machine_ticks, spawn_sidecar

ROOT = Path(__file__).resolve().parents[1]


def _step64() -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.stack([rng.uniform(0, 2, 64), rng.uniform(0.05, 1, 64), rng.uniform(0, 2, 64),
                     -rng.uniform(0, 3, 64)], axis=1).astype(np.float32)  # (64, 4)


def _model_step(scorer: Scorer) -> np.ndarray:
    """A 64-token step as `scorer`'s model reads it (its context features added, as at step 0)."""
    return scorer.model_input(_step64(), StepContext())


def in_process(model: Path, seconds: float) -> dict:
    """The eager model alone, batch 1, 64 tokens, one thread: at 10 Hz and back to back."""
    scorer = Scorer.from_checkpoint(model)
    torch.set_num_threads(1)
    step = _model_step(scorer)
    for _ in range(20):
        scorer.step_logits([step])
    at_rate = []
    for _ in range(int(seconds * 10)):
        time.sleep(0.1)
        t = time.perf_counter()
        scorer.step_logits([step])
        at_rate.append((time.perf_counter() - t) * 1e3)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        scorer.step_logits([step])
        n += 1
    rate = n / (time.perf_counter() - t0)
    return {"forward_ms_at_10hz": {"p50": float(np.percentile(at_rate, 50)),
                                   "p99": float(np.percentile(at_rate, 99))},
            "batch1_loop_steps_per_s": rate}


def run_fleet(address: str, data: str, robots: int, rate: float, duration: float, transport: str,
              tmp: Path) -> dict:
    out = tmp / f"fleet-{robots}-{rate}-{transport}.json"
    cmd = [sys.executable, "-m", "insight_cli.main", "fleet", "--address", address, "--data", data,
           "--robots", str(robots), "--rate", str(rate), "--duration", str(duration),
           "--transport", transport, "--out", str(out)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = json.loads(out.read_text())
    # the load generator's own CPU (the `insight fleet` process, start-up included) per step sent
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    r["generator_cpu_ms_per_step"] = 1e3 * cpu / max(r["offered_steps"], 1)
    return r


def _quantiles(seconds: list[float]) -> dict | None:
    a = np.asarray(seconds) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))} if a.size else None


async def idle_streams(address: str, n: int = 1000, probes: int = 100) -> dict:
    """Open `n` idle StreamSteps calls, then time health checks and ScoreStep beside them."""
    chans = [grpc.aio.insecure_channel(address) for _ in range(max(1, n // 100))]
    calls = []
    try:
        for ch in chans:
            stub = pb_grpc.HelpServiceStub(ch)
            calls += [stub.StreamSteps(timeout=600) for _ in range(n // len(chans))]
        await asyncio.sleep(1.0)
        async with grpc.aio.insecure_channel(address) as probe:
            health = health_pb2_grpc.HealthStub(probe)
            stub = pb_grpc.HelpServiceStub(probe)
            req = features_request(_step64(), "idle-probe", "e", 0)
            h, s, errors = [], [], 0
            for i in range(probes):
                t = time.perf_counter()
                try:
                    await health.Check(health_pb2.HealthCheckRequest(), timeout=5)
                    h.append(time.perf_counter() - t)
                except grpc.aio.AioRpcError:
                    errors += 1
                req.episode_id = f"e{i}"  # each probe a first step: it needs no episode state
                t = time.perf_counter()
                try:
                    await stub.ScoreStep(req, timeout=5)
                    s.append(time.perf_counter() - t)
                except grpc.aio.AioRpcError:
                    errors += 1
                await asyncio.sleep(0.01)
        return {"idle_streams": len(calls), "health": _quantiles(h), "score_step": _quantiles(s),
                "errors": errors}
    finally:
        for c in calls:
            c.cancel()
        await asyncio.gather(*(ch.close() for ch in chans))


def _floor_server(port_q) -> None:
    """FLOOR PROBE, not a help trigger: the HelpService over grpc.aio whose handlers only parse
    each request and build a reply (no features, no model, no sessions). Its CPU per step is what
    Python gRPC and protobuf alone cost at this load: the ceiling on any engine built on them."""
    from insight_client.proto.insight.v1 import help_pb2 as pb

    class Floor(pb_grpc.HelpServiceServicer):
        async def StartEpisode(self, request, context):  # noqa: N802 (the generated names)
            return pb.StartEpisodeReply(model_version="floor")

        async def EndEpisode(self, request, context):  # noqa: N802
            return pb.EpisodeSummary(robot_id=request.robot_id, episode_id=request.episode_id)

        async def StreamSteps(self, requests, context):  # noqa: N802
            async for r in requests:
                yield pb.StepReply(robot_id=r.robot_id, episode_id=r.episode_id, step_index=r.step_index,
                                   probability=1.0, help=True, reason=pb.REASON_MODEL, model_version="floor")

    async def serve() -> None:
        server = grpc.aio.server()
        pb_grpc.add_HelpServiceServicer_to_server(Floor(), server)
        port_q.put(server.add_insecure_port("127.0.0.1:0"))
        await server.start()
        await server.wait_for_termination()

    asyncio.run(serve())


def grpc_floor(args, data: str, tmp: Path) -> dict:
    """The closed-loop throughput run against `_floor_server`, with its CPU per step."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked gRPC or torch state
    port_q = ctx.Queue()
    proc = ctx.Process(target=_floor_server, args=(port_q,), daemon=True)
    proc.start()
    try:
        address = f"127.0.0.1:{port_q.get(timeout=60)}"
        cpu0 = cpu_seconds([proc.pid])
        r = run_fleet(address, data, args.throughput_robots, 1000.0, args.duration, "stream", tmp)
        cpu = cpu_seconds([proc.pid]) - cpu0
    finally:
        proc.terminate()
        proc.join()
    steps = r["completed_steps"]
    out = {"robots": args.throughput_robots, "transport": "stream", "steps_per_s": r["achieved_rate_hz"],
           "error_count": r["error_count"], "server_cpu_ms_per_step": 1e3 * cpu / steps,
           "generator_cpu_ms_per_step": r["generator_cpu_ms_per_step"],
           "projected_steps_per_s_on_2_free_cores": 2 * steps / cpu}
    print(json.dumps({"grpc_floor": out}))
    return out


def _batch_counts(grown: dict[str, float]) -> dict[str, int]:
    """Forward passes per batch-size bucket (upper bound) from the insight_batch_size histogram."""
    counts, below = {}, 0.0
    for key in sorted((k for k in grown if k.startswith("insight_batch_size_bucket:")),
                      key=lambda k: float(k.split(":")[1])):
        counts[key.split(":")[1]] = int(grown[key] - below)
        below = grown[key]
    return counts


def model_cpu_ms_per_step(model: Path, runtime: str, batch: int, seconds: float = 3.0) -> float:
    """The model's CPU per step (this thread's CPU time) at `batch` 64-token steps a pass, one
    torch thread, as a sidecar worker runs it."""
    scorer = Scorer.from_checkpoint(model, runtime=runtime)
    torch.set_num_threads(1)
    steps = [_model_step(scorer)] * batch
    for _ in range(10):
        scorer.step_logits(steps)
    n, t0, wall = 0, time.thread_time(), time.perf_counter()
    while time.perf_counter() - wall < seconds:
        scorer.step_logits(steps)
        n += 1
    return 1e3 * (time.thread_time() - t0) / (n * batch)


def targets(engine: dict, floor: dict, model_ms: float, batch: int) -> dict:
    """Issue 29's targets for one engine, each figure beside its floor and its bound (`model_ms`:
    the model's CPU per step at `batch`, the engine's mean forward batch)."""
    t = engine["throughput"]
    ratio = t["server_cpu_ms_per_step"] / (floor["server_cpu_ms_per_step"] + model_ms)
    out = {"throughput": {
        "server_cpu_ms_per_step": t["server_cpu_ms_per_step"],
        "floor_cpu_ms_per_message": floor["server_cpu_ms_per_step"],
        "model_cpu_ms_per_step": model_ms, "at_batch": batch, "ratio": ratio, "bound": 1.5,
        "met": ratio <= 1.5}}
    fleet200 = [r for r in engine["fleet"] if r["robots"] == 200]
    if fleet200:
        r = fleet200[-1]
        out["robots_200"] = {"offered_steps_per_s": r["offered_rate_hz"], "errors": r["error_count"],
                             "p99_ms": r["latency_ms"]["p99"], "duration_s": r["duration_s"],
                             "generator_cpu_ms_per_step": r["generator_cpu_ms_per_step"],
                             "bound": "offered >= 1980/s, 0 errors, p99 <= 50 ms",
                             "met": r["offered_rate_hz"] >= 1980 and r["error_count"] == 0
                             and r["latency_ms"]["p99"] <= 50.0}
        before, after = engine["rss_after_warmup"]["per_worker_mib"], r["rss_after"]["per_worker_mib"]
        ratios = [a / b for a, b in zip(after, before)]
        out["memory_200"] = {"per_worker_mib_after_warmup": before, "per_worker_mib_after_200": after,
                             "ratios": ratios, "bound": 1.10, "met": max(ratios) <= 1.10}
    return out


ENGINE_FLAGS = {"v2-bf16": ["--runtime", "bf16"],  # v2 with the reduced-precision model (docs/runtime.md)
                "v2-glibc-arenas": ["--malloc-arenas", "0"]}  # v2 with glibc's default malloc arenas


def _commit(tree: str | None) -> str:
    """The commit an engine runs from (this checkout's, "+dirty" with uncommitted changes)."""
    def git(*cmd: str) -> str:
        return subprocess.run(["git", "-C", tree or str(ROOT), *cmd], capture_output=True, text=True).stdout

    dirty = "+dirty" if git("status", "--porcelain", "-uno").strip() else ""
    return git("rev-parse", "--short", "HEAD").strip() + dirty


def measure_engine(engine: str, args, model: Path, data: str, tmp: Path) -> dict:
    flags = [] if engine == "v1" else ["--workers", str(args.workers), *ENGINE_FLAGS.get(engine, [])]
    tree = {"v1": args.v1_tree, "base": args.base_tree}.get(engine)
    served = Path(args.width_model) if engine == "v2-width" else model
    out: dict = {"engine": engine, "commit": _commit(tree), "model": str(served)}
    with spawn_sidecar(served, *flags, v1_tree=tree) as sc:
        out["startup_s"] = sc.started_s
        time.sleep(1.0)
        rss = lambda: {"total_mib": sc.total_rss_bytes() / 2**20,  # noqa: E731
                       "total_pss_mib": sc.total_pss_bytes() / 2**20,
                       "per_worker_mib": [sc.rss_bytes(p) / 2**20 for p in sc.worker_pids] or
                       [sc.rss_bytes() / 2**20]}
        out["rss_after_warmup"] = rss()
        out["fleet"] = []
        for robots in [int(r) for r in args.robots.split(",")]:
            r = run_fleet(sc.grpc_address, data, robots, 10.0, args.duration, "grpc", tmp)
            r["rss_after"] = rss()
            out["fleet"].append(r)
            print(json.dumps({"engine": engine, "robots": robots, "achieved_rate_hz": r["achieved_rate_hz"],
                              "error_count": r["error_count"], "latency_ms": r["latency_ms"]}))
        pids = [sc.proc.pid, *sc.worker_pids]
        cpu0, metrics0, ticks0 = cpu_seconds(pids), sc.metric_samples(), machine_ticks()
        r = run_fleet(sc.grpc_address, data, args.throughput_robots, 1000.0, args.duration, "stream", tmp)
        cpu, metrics = cpu_seconds(pids) - cpu0, sc.metric_samples()
        steal, ticks = (b - a for a, b in zip(ticks0, machine_ticks(), strict=True))
        grown = {k: v - metrics0.get(k, 0.0) for k, v in metrics.items()}
        passes, batched = grown.get("insight_batch_size_count", 0.0), grown.get("insight_batch_size_sum", 0.0)
        model_s = grown.get("insight_model_duration_seconds_sum", 0.0)  # an old engine may lack them
        steps = r["completed_steps"]  # (the CPU window also holds the episodes' starts and ends)
        out["throughput"] = {"robots": args.throughput_robots, "transport": "stream",
                             "steps_per_s": r["achieved_rate_hz"], "error_count": r["error_count"],
                             "errors": r["errors"], "latency_ms": r["latency_ms"],
                             # the sidecar's own CPU per step: what its cores could carry with the
                             # load generator on other cores (a projection, not a measured rate)
                             "server_cpu_ms_per_step": 1e3 * cpu / steps,
                             "projected_steps_per_s_on_2_free_cores": 2 * steps / cpu,
                             "generator_cpu_ms_per_step": r["generator_cpu_ms_per_step"],
                             # the forward passes it served (its /metrics): their sizes, their time
                             "forward_batches": _batch_counts(grown),
                             "mean_forward_batch": batched / max(passes, 1),
                             "model_wall_ms_per_step": 1e3 * model_s / max(batched, 1),
                             # the share of the run the VM's host gave to others (/proc/stat)
                             "host_steal_share": steal / max(ticks, 1)}
        print(json.dumps({"engine": engine, "throughput": out["throughput"]}))
        out["rss_after_runs"] = rss()
        if engine == "v1":  # v1 has 16 handler threads: 16 idle streams already block it
            out["idle"] = asyncio.run(idle_streams(sc.grpc_address, n=16, probes=2))
        else:
            out["idle"] = asyncio.run(idle_streams(sc.grpc_address, n=1000))
        print(json.dumps({"engine": engine, "idle": out["idle"], "rss_after_runs": out["rss_after_runs"]}))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="rollout dataset to replay (default: a 64-token fixture)")
    ap.add_argument("--model", help="checkpoint (default: the shipped model, else a random one)")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per fleet run")
    ap.add_argument("--robots", default="1,10,100,200")
    ap.add_argument("--throughput-robots", type=int, default=64)
    ap.add_argument("--workers", type=int, default=0, help="v2 worker processes (0: one per core)")
    ap.add_argument("--engines", default="base,v2", help="base: the engine before issue 29 "
                    "(--base-tree); v1: the engine before the serving-engine rewrite (--v1-tree); "
                    "v2: this one; v2-bf16: this one with --runtime bf16; v2-glibc-arenas: this one with "
                    "--malloc-arenas 0; v2-width: this one serving "
                    "--width-model")
    ap.add_argument("--base-tree", default="/tmp/base29", help="checkout of the engine before issue 29 "
                    "(0adb55b)")
    ap.add_argument("--width-model", help="the checkpoint v2-width serves: another feed-forward width, "
                    "such as a saved fold model of a --d-ff variant (the in-process loop stays --model's)")
    ap.add_argument("--v1-tree", default="/tmp/v1", help="checkout of the previous engine (d1b54d3)")
    ap.add_argument("--quick", action="store_true", help="10 s runs at 1,10,200 robots (a few minutes)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "fleet.json"))
    args = ap.parse_args()
    if args.quick:
        args.duration, args.robots = 10.0, "1,10,200"
    if ("v2-width" in args.engines.split(",")) != (args.width_model is not None):
        ap.error("--engines v2-width and --width-model CKPT go together")
    load_before = os.getloadavg()[0]
    tmp = Path(tempfile.mkdtemp(prefix="insight-bench-"))
    model = Path(args.model) if args.model else default_model_path()
    if model is None:
        torch.manual_seed(0)
        net = build_model(ModelConfig())
        model = save_checkpoint(tmp / "model", net, CheckpointMeta(model=net.config))
    data = args.data or str(write_dataset(tmp / "data", synthetic_replay_dataset(
        24, seed=0, steps=(20, 40), action_tokens=(64, 65), vocab=2048)))
    engines = [measure_engine(e, args, model, data, tmp) for e in args.engines.split(",")]
    floor = grpc_floor(args, data, tmp)
    baseline = in_process(model, 5.0 if args.quick else 15.0)
    print(json.dumps({"in_process": baseline}))
    result = {
        "benchmark": "fleet",
        "command": "python bench/fleet.py " + " ".join(sys.argv[1:]),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
                    "load_average_1m_before": load_before},
        "note": "sidecar, fleet client and baselines share the machine's cores; taken while other "
                "work ran on the machine unless load_average_1m_before is near 0",
        "data": "synthetic_replay_dataset (64 action tokens, top-K payloads)" if not args.data else args.data,
        "model": str(model),
        "in_process_eager": baseline,
        "engines": engines,
        "grpc_floor": floor,
    }
    for e in engines:
        t = e["throughput"]
        t["x_batch1_loop"] = t["steps_per_s"] / baseline["batch1_loop_steps_per_s"]
        runtime = {"v2-bf16": "bf16", "v1": "eager"}.get(e["engine"], "compiled")  # what each serves
        batch = max(1, round(t["mean_forward_batch"]))  # an engine without the batch metric: 1
        e["targets"] = targets(e, floor, model_cpu_ms_per_step(Path(e["model"]), runtime, batch), batch)
        print(json.dumps({"engine": e["engine"], "targets": e["targets"]}))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    for e in engines:
        t = e["targets"]
        line = (f"{e['engine']}: CPU/step {t['throughput']['server_cpu_ms_per_step']:.3f} ms = "
                f"{t['throughput']['ratio']:.2f}x (floor {t['throughput']['floor_cpu_ms_per_message']:.3f}"
                f" + model {t['throughput']['model_cpu_ms_per_step']:.3f} at batch "
                f"{t['throughput']['at_batch']}; bound 1.5)")
        if "robots_200" in t:
            r, m = t["robots_200"], t["memory_200"]
            line += (f"; 200 robots: offered {r['offered_steps_per_s']:.0f}/s, {r['errors']} errors, "
                     f"p99 {r['p99_ms']:.1f} ms, generator {r['generator_cpu_ms_per_step']:.3f} ms CPU/step"
                     f"; RSS x{max(m['ratios']):.2f} (bound 1.10)")
        print(line)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
