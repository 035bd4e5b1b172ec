"""ScoreSteps (the batch RPC) beside ScoreStep: steps/s and the sidecar's CPU per step, in one run.

    python bench/batch_rpc.py [--quick] [--seconds 10] [--robots 64] [--batches 8,32,64] [--workers 1]
    python bench/batch_rpc.py --serve-arg=--max-batch=64   # forward passes as large as the calls

One child sidecar (`insight_fleet.process.spawn_sidecar`, `--workers 1` by default so that one
process's CPU is read) serves the shipped model (else a seeded random one). The same closed loop
of `--robots` robots, each sending its next 64-token exact top-K step (69 generated tokens, K =
the contract's) as soon as its previous one is answered, carrying its episode state, runs:

- `unary`: one ScoreStep call per step (`AsyncHelpClient.decide`), all robots concurrent;
- `batch-B`: the robots in groups of B, one ScoreSteps call per group and round
  (`AsyncHelpClient.decide_steps`): robots / B calls in flight.

So every mode keeps the same number of steps in flight. Per mode, after a warm-up: steps/s, call
latency, the sidecar's CPU time (/proc/PID/stat, parent and workers) per answered step, this
load generator's own CPU per step (it shares the machine's cores), and from the sidecar's
/metrics the model's forward time per step and the mean forward-pass batch size. The machine
(CPU model, avx2/avx512/amx flags, load average before and after) is written beside the figures.
Numbers taken while other work runs are noisy: see `load_average_1m_before`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib.metadata
import json
import os
import platform
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from insight_client.aio_client import AsyncHelpClient
from insight_client.payload import top_k_request
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_core.contract import DEFAULT_CONTRACT
from insight_core.default_model import default_model_path
from insight_fleet.process import cpu_seconds, spawn_sidecar

ROOT = Path(__file__).resolve().parents[1]
ACTION_TOKENS = 64
T_RAW = ACTION_TOKENS + DEFAULT_CONTRACT.head_trim + DEFAULT_CONTRACT.tail_trim
K = DEFAULT_CONTRACT.top_k
CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16", "amx_int8")


def templates(n: int = 16, seed: int = 0) -> list[pb.StepRequest]:
    """Exact top-K payloads of 64 action tokens, built once (a step copies one and sets its ids)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        logits = -np.sort(-rng.normal(3.0, 2.5, (T_RAW, K)), axis=1).astype(np.float32)  # (T_raw, K)
        lse = (logits[:, 0] + rng.uniform(0.2, 2.0, T_RAW)).astype(np.float32)  # (T_raw,)
        ent = rng.uniform(0.1, 3.0, T_RAW).astype(np.float32)  # (T_raw,)
        out.append(top_k_request(logits, lse, ent, "template", "template", 0))
    return out


def own_cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system


def machine() -> dict:
    info: dict = {"cpus": os.cpu_count(), "python": platform.python_version()}
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        return info
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and "cpu_model" not in info:
            info["cpu_model"] = value.strip()
        if key.strip() == "flags" and "flags" not in info:
            present = set(value.split())
            info["flags"] = {f: f in present for f in CPU_FLAGS}
    for dist in ("torch", "grpcio", "protobuf"):
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            info[dist] = importlib.metadata.version(dist)
    return info


async def closed_loop(address: str, robots: int, batch: int, warmup_s: float, seconds: float,
                      pool: list[pb.StepRequest], measure) -> dict:
    """`robots` robots in closed loop, one step each per round; batch 0: ScoreStep per step,
    else ScoreSteps per group of `batch` robots. `measure()` snapshots (sidecar CPU, metrics)."""
    tag = uuid.uuid4().hex[:6]
    stop = asyncio.Event()
    tally = {"steps": 0, "scored": 0, "other": 0, "calls": 0}
    latencies: list[float] = []
    window = {"open": False}

    async with AsyncHelpClient(address, deadline_s=5.0) as client:
        async def caller(group: list[int]) -> None:
            episodes = {r: f"{tag}-e{r}" for r in group}
            index = 0
            while not stop.is_set():
                requests = []
                for j, r in enumerate(group):
                    req = pb.StepRequest()
                    req.CopyFrom(pool[(index + j) % len(pool)])
                    req.robot_id, req.episode_id, req.step_index = f"{tag}-r{r}", episodes[r], index
                    requests.append(req)
                t = time.perf_counter()
                decisions = (await client.decide_steps(requests) if batch
                             else [await client.decide(requests[0])])
                dt = time.perf_counter() - t
                if window["open"]:
                    latencies.append(dt)
                    tally["calls"] += 1
                    tally["steps"] += len(decisions)
                    tally["scored"] += sum(d.scored for d in decisions)
                    tally["other"] += sum(not d.scored for d in decisions)
                index += 1

        size = batch or 1
        groups = [list(range(g, min(g + size, robots))) for g in range(0, robots, size)]
        tasks = [asyncio.create_task(caller(g)) for g in groups]
        await asyncio.sleep(warmup_s)
        before, own0, t0 = measure(), own_cpu_seconds(), time.perf_counter()
        window["open"] = True
        await asyncio.sleep(seconds)
        window["open"] = False
        after, own1, wall = measure(), own_cpu_seconds(), time.perf_counter() - t0
        stop.set()
        await asyncio.gather(*tasks)
        fail_safes = dict(client.decider.fail_safes)  # by cause, warm-up included
        refusals = client.decider.rejections.total

    steps = max(tally["steps"], 1)
    cpu = after["cpu"] - before["cpu"]
    def grown(name: str) -> float:
        return after["metrics"].get(name, 0.0) - before["metrics"].get(name, 0.0)

    passes, batched = grown("insight_batch_size_count"), grown("insight_batch_size_sum")
    model_s = grown("insight_model_duration_seconds_sum")
    lat = np.asarray(latencies) * 1e3 if latencies else np.zeros(1)
    return {
        "mode": f"batch-{batch}" if batch else "unary", "robots": robots, "steps_per_call": size,
        "calls_in_flight": len(groups), "seconds": wall, "steps": tally["steps"],
        "scored": tally["scored"], "not_scored": tally["other"], "client_fail_safes": fail_safes,
        "refused": refusals,
        "steps_per_s": tally["steps"] / wall,
        "call_latency_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99))},
        "server_cpu_ms_per_step": 1e3 * cpu / steps,
        "projected_steps_per_s_on_2_free_cores": 2 * steps / cpu if cpu else None,
        "client_cpu_ms_per_step": 1e3 * (own1 - own0) / steps,
        # the model's share (forward passes; the batcher's other model-thread work not included)
        "model_ms_per_step": 1e3 * model_s / max(batched, 1),
        "mean_forward_batch": batched / passes if passes else None,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="checkpoint (default: the shipped model, else a seeded random one)")
    ap.add_argument("--robots", type=int, default=64)
    ap.add_argument("--batches", default="8,32,64", help="ScoreSteps group sizes (besides unary)")
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per mode")
    ap.add_argument("--warmup", type=float, default=2.0, help="unmeasured seconds before each mode")
    ap.add_argument("--workers", type=int, default=1, help="sidecar worker processes")
    ap.add_argument("--runtime", default="auto", help="the sidecar's --runtime")
    ap.add_argument("--serve-arg", action="append", default=[],
                    help="another `insight serve` argument, e.g. --serve-arg=--max-batch=64 (repeatable)")
    ap.add_argument("--quick", action="store_true", help="5 s per mode, 1 s warm-up")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "batch_rpc.json"))
    args = ap.parse_args()
    if args.quick:
        args.seconds, args.warmup = 5.0, 1.0
    batches = [int(b) for b in args.batches.split(",") if b]
    load_before = os.getloadavg()[0]
    model = Path(args.model) if args.model else default_model_path()
    if model is None:  # a paper-sized strong model, seeded (torch only for this)
        import torch

        from insight_core.checkpoint import CheckpointMeta, save_checkpoint
        from insight_core.models import ModelConfig, build_model

        torch.manual_seed(0)
        net = build_model(ModelConfig())
        model = save_checkpoint(Path(tempfile.mkdtemp(prefix="insight-bench-")) / "model", net,
                                CheckpointMeta(model=net.config))
    pool = templates()
    modes = []
    flags = ("--workers", str(args.workers), "--runtime", args.runtime, *args.serve_arg)
    with spawn_sidecar(model, *flags) as sc:
        pids = [sc.proc.pid, *sc.worker_pids]

        def measure() -> dict:
            return {"cpu": cpu_seconds(pids), "metrics": sc.metric_samples()}

        for batch in [0, *batches]:
            r = asyncio.run(closed_loop(sc.grpc_address, args.robots, batch, args.warmup, args.seconds,
                                        pool, measure))
            print(json.dumps(r))
            modes.append(r)
    unary = modes[0]
    for r in modes:
        r["server_cpu_x_unary"] = r["server_cpu_ms_per_step"] / unary["server_cpu_ms_per_step"]
        r["steps_per_s_x_unary"] = r["steps_per_s"] / unary["steps_per_s"]
    result = {
        "benchmark": "batch_rpc",
        "command": "python bench/batch_rpc.py " + " ".join(sys.argv[1:]),
        "machine": {**machine(), "load_average_1m_before": load_before,
                    "load_average_1m_after": os.getloadavg()[0]},
        "note": "sidecar and load generator share the machine's cores; closed loop, the same steps "
                "in flight in every mode (robots); 64-token exact top-K steps",
        "model": str(model), "sidecar_flags": list(flags), "modes": modes,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
