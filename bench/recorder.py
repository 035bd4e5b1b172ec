"""Recorder overhead on scoring: the same sidecar with recording off and on, in the same run.

    python bench/recorder.py [--quick] [--out bench/results/recorder.json]

One scoring core (a random-init paper-sized strong model, seeded) behind a real gRPC server on
loopback; its `recorder` is switched off and on between interleaved blocks (off, on, off, on, ...)
so that drift of a shared machine falls on both alike. Payload: features [64, 4] (form 1).
- P1 latency: one robot, one ScoreStep every 1/rate s on a fixed schedule (open loop), client
  round trip p50/p90/p99.
- P2 throughput: 4 robots sending back to back (closed loop), scored steps per second.
Targets (issue 13): p50 change <= 5 %, throughput change <= 10 %.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch
from prometheus_client import CollectorRegistry

from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_core.checkpoint import CheckpointMeta, save_checkpoint
from insight_core.models import ModelConfig, build_model
from insight_core.scoring import Scorer
from insight_server.config import CoreConfig, GrpcOptions
from insight_server.grpc_server import build_grpc_server
from insight_server.model_holder import ModelHolder
from insight_server.payload import StepInput
from insight_server.prometheus import Metrics
from insight_server.recorder import Recorder
from insight_server.service import ScoringCore


def _features(rng: np.random.Generator, t: int = 64) -> np.ndarray:
    return np.stack([rng.uniform(0, 3, t), rng.uniform(0.05, 1, t), rng.uniform(0, 3, t),
                     -rng.uniform(0, 5, t)], axis=1).astype(np.float32)  # (T, 4)


def _p1(client: HelpClient, xs: list[np.ndarray], episode: str, rate_hz: float) -> list[float]:
    lat, period = [], 1.0 / rate_hz
    t0 = time.perf_counter()
    for i, x in enumerate(xs):
        due = t0 + i * period
        time.sleep(max(0.0, due - time.perf_counter()))
        client.score(features_request(x, "p1-robot", episode, i))
        lat.append(time.perf_counter() - due)
    client.end_episode("p1-robot", episode, "success")
    return lat


def _p2(address: str, xs: list[np.ndarray], block: str, seconds: float, robots: int = 4) -> int:
    counts = [0] * robots
    stop = time.perf_counter() + seconds

    def robot(r: int) -> None:
        c = HelpClient(address, deadline_s=5.0)
        i = 0
        while time.perf_counter() < stop:
            c.score(features_request(xs[i % len(xs)], f"p2-robot-{r}", block, i))
            i += 1
        c.end_episode(f"p2-robot-{r}", block, "success")
        counts[r] = i
        c.close()

    threads = [threading.Thread(target=robot, args=(r,)) for r in range(robots)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(counts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short blocks (a smoke run, noisier)")
    ap.add_argument("--rate-hz", type=float, default=20.0)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "recorder.json"))
    args = ap.parse_args()
    blocks, p1_steps, p2_s = (2, 40, 1.0) if args.quick else (6, 100, 3.0)
    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="insight-bench-recorder-"))
    try:
        torch.manual_seed(0)
        model = build_model(ModelConfig()).eval()
        ckpt = save_checkpoint(tmp / "model", model, CheckpointMeta(ModelConfig()))
        registry = CollectorRegistry()
        metrics = Metrics(registry)
        core = ScoringCore(ModelHolder(Scorer.from_checkpoint(ckpt), ckpt, metrics), metrics, CoreConfig())
        recorder = Recorder(tmp / "rec", 1 << 30, registry, "0")
        server, port = build_grpc_server(core, GrpcOptions(address="127.0.0.1:0"))
        address = f"127.0.0.1:{port}"
        rng = np.random.default_rng(0)
        xs = [_features(rng) for _ in range(64)]
        client = HelpClient(address, deadline_s=5.0)
        client.wait_ready(10)
        _p1(client, xs[:20], "warm-up", args.rate_hz)
        lat: dict[str, list[float]] = {"off": [], "on": []}
        steps: dict[str, int] = {"off": 0, "on": 0}
        pairs: list[tuple[float, float]] = []  # per (off, on) block pair: p50 ratio, throughput ratio
        for b in range(2 * blocks):  # off, on, off, on, ...
            mode = "on" if b % 2 else "off"
            core.recorder = recorder if mode == "on" else None
            block_lat = _p1(client, [xs[i % len(xs)] for i in range(p1_steps)], f"p1-{b}", args.rate_hz)
            block_steps = _p2(address, xs, f"p2-{b}", p2_s)
            lat[mode] += block_lat
            steps[mode] += block_steps
            if mode == "off":
                off_block = (float(np.median(block_lat)), block_steps)
            else:
                pairs.append((float(np.median(block_lat)) / off_block[0], block_steps / off_block[1]))
        core.recorder = None
        recorder.close()  # flush; then count what the measured blocks recorded
        recorded = {k: registry.get_sample_value(n, lab) for k, n, lab in (
            ("recorded_steps", "insight_recorded_steps_total", {}),
            ("dropped_queue_full", "insight_recorder_dropped_total", {"reason": "queue_full"}),
            ("bytes", "insight_recorder_bytes", {}))}
        # The request path's share: one record_step (a queue put) on a real step and its result.
        recorder = Recorder(tmp / "rec-us", 1 << 30, None, "0")
        step = StepInput("us-robot", "us-episode", 0, "", False, "features", {"values": xs[0]})
        result = core.score_step(step, "bench", time.perf_counter())
        contract, digest, n = core.models.current.contract, step.digest(), 2000
        t0 = time.perf_counter()
        for _ in range(n):
            recorder.record_step(step, xs[0], result, contract, digest)
        record_step_us = (time.perf_counter() - t0) / n * 1e6
        client.close()
        server.stop(1.0)
        core.close()
        recorder.close()
        out = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                           "load_avg_1m": os.getloadavg()[0], "note": "compare on vs off within this run"},
               "config": {"blocks_per_mode": blocks, "p1_steps_per_block": p1_steps,
                          "p1_rate_hz": args.rate_hz, "p2_seconds_per_block": p2_s, "p2_robots": 4,
                          "tokens": 64, "recorder_flush_s": recorder.flush_s,
                          "recorder_batch_rows": recorder.batch_rows}}
        for mode in ("off", "on"):
            a = np.array(lat[mode]) * 1e3
            out[mode] = {"p1_ms": {q: float(np.percentile(a, int(q[1:]))) for q in ("p50", "p90", "p99")},
                         "p2_steps_per_s": steps[mode] / (blocks * p2_s)}
        out["change"] = {"p1_p50": out["on"]["p1_ms"]["p50"] / out["off"]["p1_ms"]["p50"] - 1,
                         "p1_p99": out["on"]["p1_ms"]["p99"] / out["off"]["p1_ms"]["p99"] - 1,
                         "p2_throughput": out["on"]["p2_steps_per_s"] / out["off"]["p2_steps_per_s"] - 1,
                         # median over adjacent (off, on) block pairs: robust to a shared machine's drift
                         "paired_median_p1_p50": float(np.median([p for p, _ in pairs])) - 1,
                         "paired_median_p2_throughput": float(np.median([t for _, t in pairs])) - 1}
        out["recorder"] = recorded
        rec = out["recorder"]
        rec["record_step_us"] = record_step_us
        rec["bytes_per_step"] = rec["bytes"] / max(1.0, rec["recorded_steps"])
        print(json.dumps(out, indent=2))
        Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
