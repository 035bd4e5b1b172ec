"""Where one worker's CPU goes per scored step: py-spy on a one-process sidecar under closed-loop
robots, summarised as the share of each part of the per-step work.

    python bench/profile_worker.py [--robots 64] [--seconds 15] [--tree DIR] [--label TEXT] [--out FILE]

`--tree DIR` profiles another checkout's sidecar (`git worktree add /tmp/before COMMIT`), so a
change is profiled before and after on the same machine.

A sidecar with `--workers 1` (one process: the event loop, the model thread and /metrics in one
place) serves the shipped model; `insight fleet` drives `--robots` closed-loop robots on streams
(each sends its next step when the reply comes) with the benchmark's 64-token top-K steps; after a
warm-up, `py-spy record --nonblocking` samples the sidecar's busy threads for `--seconds` at
`--rate` Hz. Each sampled stack is put in the first part (in the order of `PARTS`) whose pattern
matches one of its frames, so a stack inside the model's forward pass counts as the model however
it was reached. The text summary (and the collapsed stacks beside it, not committed) go to `--out`.

Needs py-spy (the `dev` extra) and the permission to read another process's memory (root, or
ptrace_scope 0). The load generator shares the machine's cores: the shares are what the worker
spends its time on under this load, not a rate.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from insight_core.default_model import default_model_path
from insight_core.research.datasets import write_dataset
from insight_core.research.synthetic import synthetic_replay_dataset
from insight_fleet.process import spawn_sidecar

ROOT = Path(__file__).resolve().parents[1]

# (part, pattern over one frame "function (file:line)"), first match wins for a stack.
PARTS = [
    ("model forward (torch / compiled runtime)", r"step_logits|insight_core/runtime\.py|/torch/"),
    ("features from the top-K payload", r"insight_core/features\.py|insight_core/logit_stats\.py|"
                                        r"server/payload\.py"),
    ("episode state (open, seal, next)", r"server/episode_state\.py"),
    ("metrics (prometheus-client)", r"prometheus_client/|server/prometheus\.py"),
    ("request decode (protobuf -> StepInput)", r"step_from_proto|decode_array|FromString|\(parse "),
    ("reply encode (StepResult -> protobuf -> bytes)", r"reply_to_proto|SerializeToString|episode_to_proto"),
    ("decision and result", r"server/service\.py"),
    ("batcher hand-off (lanes, futures, wake-ups)", r"server/batcher\.py"),
    ("servicer glue (server/grpc_server.py)", r"server/grpc_server\.py"),
    # py-spy sees Python frames only: the C core's and cygrpc's message work (HTTP/2, reads and
    # writes, the completion queue) runs in callbacks the event loop calls, so it shows as the loop.
    ("gRPC aio and asyncio (C-level callbacks the loop runs)", r"asyncio/|grpc/|cygrpc"),
]
OTHER = "other"
# A thread sampled while it waits (py-spy's idle detection misses some with --nonblocking): the
# model thread on its condition, the loop in epoll, an idle executor worker. Not work: left out.
WAITING = re.compile(r"^(Condition\.wait \(threading|EpollSelector\.select|"
                     r"_worker \(concurrent/futures/thread|Thread\.run \(threading|Event\.wait|"
                     r"Thread\._wait_for_tstate_lock)")
IDLE = "waiting"


def classify(stack: list[str]) -> str:
    if WAITING.match(stack[-1]):
        return IDLE
    for part, pattern in PARTS:
        if any(re.search(pattern, frame) for frame in stack):
            return part
    return OTHER


def parse_raw(text: str) -> collections.Counter:
    """py-spy's raw (collapsed) output: `frame;frame;... count` per line -> samples per part."""
    parts: collections.Counter = collections.Counter()
    for line in text.splitlines():
        stack, _, count = line.rpartition(" ")
        if stack and count.isdigit():
            parts[classify(stack.split(";"))] += int(count)
    return parts


def cpu_flags() -> str:
    info = Path("/proc/cpuinfo").read_text()
    model = re.search(r"model name\s*:\s*(.*)", info)
    flags = set(re.search(r"flags\s*:\s*(.*)", info)[1].split())
    have = [f for f in ("avx2", "avx512f", "amx_tile") if f in flags]
    name = model[1] if model else platform.processor()
    return f"{name} ({', '.join(have) or 'no AVX2'}), {os.cpu_count()} cpus"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--warmup-s", type=float, default=5.0)
    ap.add_argument("--rate", type=int, default=250, help="py-spy samples per second")
    ap.add_argument("--model", default=str(default_model_path()))
    ap.add_argument("--tree", default=None, help="serve from this checkout (insight_fleet.process v1_tree)")
    ap.add_argument("--label", default="", help="what this run profiles (a commit, a change)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "profile_worker.txt"))
    args = ap.parse_args()
    if shutil.which("py-spy") is None:
        print("bench/profile_worker.py: py-spy not found (pip install -e '.[dev]')", file=sys.stderr)
        return 2
    out = Path(args.out)
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        data = tmp / "replay"
        write_dataset(data, synthetic_replay_dataset())
        with spawn_sidecar(Path(args.model), "--workers", "1", v1_tree=args.tree) as sc:
            duration = args.warmup_s + args.seconds + 5.0
            report = tmp / "fleet.json"
            fleet = subprocess.Popen(
                [sys.executable, "-m", "insight_cli.main", "fleet", "--address", sc.grpc_address,
                 "--data", str(data), "--robots", str(args.robots), "--rate", "1000", "--duration",
                 str(duration), "--transport", "stream", "--out", str(report)],
                stdout=subprocess.DEVNULL)
            time.sleep(args.warmup_s)
            raw = tmp / "stacks.txt"
            spy = ["py-spy", "record", "--pid", str(sc.proc.pid), "--duration", str(int(args.seconds)),
                   "--rate", str(args.rate), "--format", "raw", "--nonblocking", "--output", str(raw)]
            subprocess.run(spy, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            fleet.wait(timeout=duration + 60)
            fleet_report = json.loads(report.read_text())
        text = raw.read_text()
    parts = parse_raw(text)
    total = sum(n for part, n in parts.items() if part != IDLE)
    lines = [f"# bench/profile_worker.py {args.label}".rstrip(),
             f"machine: {cpu_flags()}",
             f"load: {args.robots} closed-loop robots on streams, 64-token top-K steps, one worker process; "
             f"{fleet_report['achieved_rate_hz']:.0f} steps/s answered, {fleet_report['error_count']} errors "
             f"(load generator on the same cores)",
             f"py-spy: {total} samples of working threads over {args.seconds:.0f} s at {args.rate} Hz "
             f"({parts[IDLE]} more of threads waiting, left out)",
             "", f"{'share':>6}  part"]
    for part, _ in [*PARTS, (OTHER, "")]:
        lines.append(f"{100 * parts[part] / max(total, 1):5.1f} %  {part}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".stacks.txt").write_text(text)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
