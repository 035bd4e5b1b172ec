"""Fleet benchmark: the simulator at 1, 10 and 100 robots at 10 Hz against one sidecar process.

    python bench/fleet.py [--data DS] [--duration 30] [--out bench/results/fleet.json]

Sidecar and fleet run as two processes, pinned to one core each where there are two. Without
`--data` the fixture `synthetic_replay_dataset` (64 action tokens per step, recorded top-K
payloads) is replayed. Each row also carries the in-process model time of the same checkpoint
measured in this run (a batch of one 64-token step), as the baseline the round trip is compared
against.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from insight_core.checkpoint import CheckpointMeta, save_checkpoint
from insight_core.datasets import write_dataset
from insight_core.default_model import default_model_path
from insight_core.models import ModelConfig, build_model
from insight_core.scoring import Scorer
from insight_core.synthetic import synthetic_replay_dataset
from insight_server.process import spawn_sidecar

ROOT = Path(__file__).resolve().parents[1]


def model_time_ms(model: Path, repeats: int = 300) -> dict:
    scorer = Scorer.from_checkpoint(model)
    torch.set_num_threads(1)
    step = np.abs(np.random.default_rng(0).normal(size=(64, 4))).astype(np.float32) * [1, 0.1, 1, -1]
    step = step.astype(np.float32)
    for _ in range(20):
        scorer.step_logits([step])
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        scorer.step_logits([step])
        times.append((time.perf_counter() - t) * 1e3)
    return {"p50": float(np.percentile(times, 50)), "p99": float(np.percentile(times, 99))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", help="rollout dataset to replay (default: a 64-token fixture)")
    ap.add_argument("--model", help="checkpoint (default: the shipped model, else a random one)")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--robots", default="1,10,100")
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--transport", default="grpc", choices=["grpc", "stream"])
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "fleet.json"))
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="insight-bench-"))
    model = Path(args.model) if args.model else default_model_path()
    if model is None:
        torch.manual_seed(0)
        net = build_model(ModelConfig())
        model = save_checkpoint(tmp / "model", net, CheckpointMeta(model=net.config))
    data = args.data or str(write_dataset(tmp / "data", synthetic_replay_dataset(
        24, seed=0, steps=(20, 40), action_tokens=(64, 65), vocab=2048)))
    cpus = sorted(os.sched_getaffinity(0))
    sidecar_cpu, fleet_cpu = (cpus[0], cpus[1]) if len(cpus) >= 2 else (None, None)
    rows = []
    for robots in [int(r) for r in args.robots.split(",")]:
        with spawn_sidecar(model, cpu=sidecar_cpu) as sidecar:
            out = tmp / f"fleet-{robots}.json"
            cmd = [sys.executable, "-m", "insight_core.cli.main", "fleet", "--address", sidecar.grpc_address,
                   "--data", data, "--robots", str(robots), "--rate", str(args.rate),
                   "--duration", str(args.duration), "--transport", args.transport, "--out", str(out)]
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL,
                           preexec_fn=(lambda: os.sched_setaffinity(0, {fleet_cpu})) if fleet_cpu is not None
                           else None)
            report = json.loads(out.read_text())
        rows.append(report)
        print(json.dumps({k: report[k] for k in ("robots", "offered_rate_hz", "achieved_rate_hz",
                                                  "error_count", "latency_ms")}))
    result = {
        "benchmark": "fleet",
        "command": "python bench/fleet.py " + " ".join(sys.argv[1:]),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__},
        "data": "synthetic_replay_dataset (64 action tokens, top-K payloads)" if not args.data else args.data,
        "model": str(model),
        "in_process_model_ms_batch1_64_tokens": model_time_ms(model),
        "rows": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
