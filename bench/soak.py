"""Soak: a real sidecar under an hour of mixed good and hostile traffic with reloads; each
process's resident memory sampled along the way, and whether its growth stops or keeps going.

    python bench/soak.py [--duration-s 3600] [--reload-every-s 90] [--out bench/results/soak.json]
    python bench/soak.py --duration-s 90 --reload-every-s 20 --warmup-s 20 --sample-every-s 10  # a check

The sidecar is `insight serve` as a child process (`insight_fleet.process.spawn_sidecar`), the
shipped model, `--workers` workers (0: one per core, 2 on this machine). Beside it, in this
process, for `--duration-s`:
- good traffic: `--robots` robots at 10 Hz (`insight_fleet.loadgen`, half unary ScoreStep, half
  StreamSteps), replaying the 64-token top-K fixture bench/fleet.py replays, in back-to-back
  fleet runs of `--chunk-s` (new connections each run, as robots that come and go);
- hostile traffic at `--hostile-rate` requests/s: bench/fuzz.py's generators (random bytes,
  mutated valid requests, hostile values and shapes, forged episode states, decode-failed steps,
  oversized tasks) on every public method and StreamSteps, plus one request over the
  sidecar's message limit in every `OVERSIZE_EVERY`;
- a model reload (AdminService.ReloadModel, every worker reloads) every `--reload-every-s`,
  each with the workers' RSS just before and after it (`reload_rss`, `reload_step_mib`).
Every `--sample-every-s` it records the time, each process's VmRSS / RssAnon / RssFile / RssShmem (parent
and workers, /proc), and the cumulative counts: the sidecar's own (its /metrics: steps scored,
requests rejected, reloads) and the load generators' (good steps sent / answered, hostile sent
by status, reloads done).

The verdict, computed from the series, per worker (the rule is written into the JSON too):
RSS after warm-up is the first sample at or after `--warmup-s`; growth % is end over that.
The slope is the least-squares fit of RSS (MiB) against time (hours) over the samples of the
last half of the run. Growth "stopped" when that slope is at most `STOPPED_MIB_PER_H` MiB/hour;
the issue's target is end RSS within 20 % of after warm-up. The machine's load changes how
many requests an hour carries, not what each costs in memory: read the counts beside the RSS.
`--malloc-arenas N` serves with `insight serve --malloc-arenas N` (glibc's malloc arenas per
worker; 0: glibc's default; without it, the sidecar's default, 2). The hours committed before that
default used `--malloc-arena-max N`, the same cap through the MALLOC_ARENA_MAX environment variable.
`--gc-probe` (a diagnostic, needs gdb and ptrace): after the last sample, in each worker, a full
`gc.collect()` (live Scorer objects counted before and after), then glibc's `malloc_trim(0)`,
each worker's RSS after each: what of the growth was cyclic garbage, what the allocator kept.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections import Counter
from pathlib import Path

import numpy as np
from batch_rpc import machine
from fuzz import UNARY, Tally, fuzz_grpc

from insight_client.grpc_client import HelpClient
from insight_core.default_model import default_model_path
from insight_core.research.datasets import write_dataset
from insight_core.research.synthetic import synthetic_replay_dataset
from insight_fleet.loadgen import FleetConfig, run_fleet
from insight_fleet.process import spawn_sidecar

ROOT = Path(__file__).resolve().parents[1]
STOPPED_MIB_PER_H = 5.0  # last-half slope at or under this: growth stopped (fixed before any run)
TARGET_GROWTH_PCT = 20.0  # the target: end RSS within 20 % of after warm-up
OVERSIZE_EVERY = 50  # one request past the sidecar's message limit per this many hostile ones
SERVER_COUNTERS = ("insight_steps_scored_total", "insight_requests_rejected_total",
                   "insight_model_reloads_total", "insight_episodes_started_total")


def proc_memory(pid: int) -> dict | None:
    """VmRSS, RssAnon, RssFile and RssShmem of `pid` in MiB (None once the process is gone)."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except FileNotFoundError:
        return None
    out = {}
    for line in lines:
        key, _, value = line.partition(":")
        if key in ("VmRSS", "RssAnon", "RssFile", "RssShmem"):
            out[key] = round(int(value.split()[0]) / 1024, 1)
    return out


def server_counts(metrics_port: int) -> dict:
    """The sidecar's cumulative counters (summed over labels) from its /metrics."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10).read().decode()
    out = dict.fromkeys(SERVER_COUNTERS, 0.0)
    for line in text.splitlines():
        name = line.split("{", 1)[0].split(" ", 1)[0]
        if name in out:
            out[name] += float(line.rsplit(" ", 1)[1])
    return {k.removesuffix("_total"): int(v) for k, v in out.items()}


class Counts:
    """The load generators' cumulative counts, shared between their threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.good: Counter = Counter()
        self.hostile = Tally()
        self.reloads: Counter = Counter()
        self.reload_rss: list[dict] = []
        self.errors: list[str] = []

    def snapshot(self) -> dict:
        with self.lock:
            return {"good": dict(self.good), "hostile_sent": sum(self.hostile.sent.values()),
                    "hostile_statuses": _merge(self.hostile.statuses), "reloads": dict(self.reloads)}


def _merge(statuses: dict[str, Counter]) -> dict:
    total: Counter = Counter()
    for c in statuses.values():
        total.update(c)
    return dict(total)


def good_traffic(address: str, data: str, robots: int, transport: str, end: float, chunk_s: float,
                 counts: Counts) -> None:
    """Back-to-back fleet runs of `chunk_s` until `end`; each run's report added to `counts`."""
    while (left := end - time.monotonic()) > 5.0:
        cfg = FleetConfig(address=address, data=data, robots=robots, rate_hz=10.0,
                          duration_s=min(chunk_s, left), transport=transport, timeout_s=2.0)
        try:
            r = run_fleet(cfg)
        except Exception as e:  # noqa: BLE001 (recorded, and the soak goes on)
            with counts.lock:
                counts.errors.append(f"good/{transport}: {e!r}")
            time.sleep(1.0)
            continue
        with counts.lock:
            counts.good.update({f"{transport}_offered": r["offered_steps"],
                                f"{transport}_answered": r["completed_steps"],
                                f"{transport}_errors": r["error_count"], f"{transport}_runs": 1})


async def _oversize(address: str, limit: int, tally: Tally) -> None:
    import grpc
    import grpc.aio

    async with grpc.aio.insecure_channel(address) as ch:
        try:
            await ch.unary_unary("/insight.v1.HelpService/ScoreStep")(b"\x0a" + os.urandom(limit + 1024),
                                                                   timeout=10.0)
            tally.add("grpc/oversize", "OK")
        except grpc.aio.AioRpcError as e:
            tally.add("grpc/oversize", e.code().name)


def hostile_traffic(address: str, rate: float, end: float, seed: int, limit: int, counts: Counts) -> None:
    """bench/fuzz.py's inputs on every public method at about `rate` requests/s until `end`."""
    rng = np.random.default_rng(seed)
    methods = (*UNARY, "StreamSteps")
    per_method = max(1, OVERSIZE_EVERY // len(methods))
    batch = per_method * len(methods)
    t0, sent = time.monotonic(), 0
    while time.monotonic() < end:
        tally = Tally()
        try:
            asyncio.run(fuzz_grpc(address, dict.fromkeys(methods, per_method), rng, tally, concurrency=8))
            asyncio.run(_oversize(address, limit, tally))
        except Exception as e:  # noqa: BLE001
            with counts.lock:
                counts.errors.append(f"hostile: {e!r}")
        with counts.lock:
            for where, c in tally.statuses.items():
                counts.hostile.statuses.setdefault(where, Counter()).update(c)
            counts.hostile.sent.update(tally.sent)
            counts.hostile.fail_open += tally.fail_open
            counts.hostile.hangs += tally.hangs
        sent += batch + 1
        pause = t0 + sent / rate - time.monotonic()
        if pause > 0:
            time.sleep(min(pause, max(0.0, end - time.monotonic())))


def reloads(address: str, every_s: float, end: float, counts: Counts, stop: threading.Event,
            pids: dict[str, int], t0: float) -> None:
    """AdminService.ReloadModel every `every_s` (the first one `every_s` in), each with the
    workers' VmRSS just before and just after it (`counts.reload_rss`)."""
    rss = lambda: {n: (proc_memory(p) or {}).get("VmRSS") for n, p in pids.items()}  # noqa: E731
    with HelpClient(address, deadline_s=30.0) as client:
        while not stop.wait(every_s) and time.monotonic() < end:
            before = rss()
            try:
                r = client.reload_model()
                key = "ok" if r.reloaded else f"refused: {r.error}"
            except Exception as e:  # noqa: BLE001
                key = f"error: {type(e).__name__}"
            with counts.lock:
                counts.reloads[key] += 1
                counts.reload_rss.append({"t_s": round(time.monotonic() - t0, 1), "result": key,
                                          "before_mib": before, "after_mib": rss()})


def slope_mib_per_h(t_s: list[float], mib: list[float]) -> float | None:
    """Least-squares slope of RSS against time, MiB per hour (None under 3 points)."""
    if len(t_s) < 3:
        return None
    return float(np.polyfit(np.asarray(t_s) / 3600.0, np.asarray(mib), 1)[0])


GC_PROBE = """\
import gc, json
from insight_core.scoring import Scorer
count = lambda: sum(isinstance(o, Scorer) for o in gc.get_objects())
before = count()
freed = gc.collect()
json.dump({"scorers_before": before, "collected_objects": freed, "scorers_after": count()}, open(OUT, "w"))
"""


def _gdb(pid: int, *commands: str) -> list[str]:
    """Run gdb `commands` in process `pid` (attached for the call only); the `$N = ...` lines."""
    cmd = ["gdb", "-batch", "-p", str(pid)]
    for c in commands:
        cmd += ["-ex", c]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    return [line for line in r.stdout.splitlines() if line.startswith("$")]


def gc_probe_worker(pid: int, tmp: Path) -> dict:
    """DIAGNOSTIC, run after the soak's last sample: what of a worker's RSS is garbage. In the
    worker, through gdb: a full `gc.collect()` (live Scorer objects counted before and after),
    then glibc's `malloc_trim(0)`; VmRSS / RssAnon before and after each."""
    if shutil.which("gdb") is None:
        return {"error": "gdb not installed"}
    out_file, code_file = tmp / f"gc-{pid}.json", tmp / f"gc-{pid}.py"
    code_file.write_text(GC_PROBE.replace("OUT", repr(str(out_file))))
    before = proc_memory(pid)
    _gdb(pid, "call (int) PyGILState_Ensure()",
         f"call (int) PyRun_SimpleString(\"exec(open('{code_file}').read())\")",
         "call (void) PyGILState_Release($1)")
    time.sleep(1.0)
    collected = proc_memory(pid)
    trim = _gdb(pid, "call (int) malloc_trim(0)")
    time.sleep(1.0)
    result = json.loads(out_file.read_text()) if out_file.exists() else {"error": "the gc call did not run"}
    return {"before": before, "after_gc_collect": collected, "after_malloc_trim": proc_memory(pid),
            "malloc_trim_returned": trim, **result}


def to_json(result: dict) -> str:
    """The result as JSON, each sample of its series (the bulk of it) on one compact line."""
    rows = ",\n  ".join(json.dumps(x, separators=(",", ":")) for x in result["series"])
    return json.dumps({**result, "series": "@series@"}, indent=1).replace(
        '"@series@"', f"[\n  {rows}\n ]") + "\n"


def reload_steps(reload_rss: list[dict], names: list[str]) -> dict:
    """Per process: the mean and median VmRSS change across one reload (after minus before)."""
    out = {}
    for name in names:
        d = [r["after_mib"][name] - r["before_mib"][name] for r in reload_rss
             if r["after_mib"].get(name) is not None and r["before_mib"].get(name) is not None]
        if d:
            out[name] = {"reloads": len(d), "mean": round(float(np.mean(d)), 1),
                         "median": round(float(np.median(d)), 1), "sum": round(float(np.sum(d)), 1)}
    return out


def verdict(series: list[dict], names: list[str], warmup_s: float, duration_s: float) -> dict:
    """Per process: RSS after warm-up, at the end, max, growth %, the last half's slope, stopped."""
    out = {}
    for name in names:
        pts = [(s["t_s"], s["rss"][name]["VmRSS"]) for s in series if s["rss"].get(name)]
        if not pts:
            continue
        warm = next((m for t, m in pts if t >= warmup_s), pts[-1][1])
        end = pts[-1][1]
        half = [(t, m) for t, m in pts if t >= duration_s / 2]
        slope = slope_mib_per_h([t for t, _ in half], [m for _, m in half])
        anon = [(s["t_s"], s["rss"][name]["RssAnon"]) for s in series
                if s["rss"].get(name) and s["t_s"] >= duration_s / 2]
        out[name] = {"rss_after_warmup_mib": warm, "rss_end_mib": end, "rss_max_mib": max(m for _, m in pts),
                     "growth_pct": round(100 * (end / warm - 1), 1),
                     "last_half_slope_mib_per_h": None if slope is None else round(slope, 2),
                     "last_half_anon_slope_mib_per_h": (lambda v: None if v is None else round(v, 2))(
                         slope_mib_per_h([t for t, _ in anon], [m for _, m in anon])),
                     "last_half_points": len(half),
                     "growth_stopped": slope is not None and slope <= STOPPED_MIB_PER_H,
                     "within_target": 100 * (end / warm - 1) <= TARGET_GROWTH_PCT}
    return out


def run(args) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="insight-soak-"))
    data = str(write_dataset(tmp / "data", synthetic_replay_dataset(
        24, seed=0, steps=(20, 40), action_tokens=(64, 65), vocab=2048)))
    model = default_model_path()
    counts, stop = Counts(), threading.Event()
    limit = 4 * 1024 * 1024  # ServeConfig.max_message_bytes, the default the sidecar runs with
    arenas = [] if args.malloc_arenas is None else ["--malloc-arenas", str(args.malloc_arenas)]
    with spawn_sidecar(None, "--workers", str(args.workers), *arenas) as sc:
        names = {"parent": sc.proc.pid} | {f"worker{i}": p for i, p in enumerate(sc.worker_pids)}
        print(json.dumps({"started_s": round(sc.started_s, 1), "pids": names}), flush=True)
        t0 = time.monotonic()
        end = t0 + args.duration_s
        rss0 = {n: proc_memory(p) for n, p in names.items()}
        half = args.robots // 2
        threads = [threading.Thread(target=good_traffic, args=(sc.grpc_address, data, half, "grpc", end,
                                                               args.chunk_s, counts), daemon=True),
                   threading.Thread(target=good_traffic, args=(sc.grpc_address, data, args.robots - half,
                                                               "stream", end, args.chunk_s, counts),
                                    daemon=True),
                   threading.Thread(target=hostile_traffic, args=(sc.grpc_address, args.hostile_rate, end,
                                                                  args.seed, limit, counts), daemon=True),
                   threading.Thread(target=reloads, args=(sc.grpc_address, args.reload_every_s, end, counts,
                                                          stop, names, t0), daemon=True)]
        for th in threads:
            th.start()
        series = []
        while True:
            now = time.monotonic()
            sample = {"t_s": round(now - t0, 1), "rss": {n: proc_memory(p) for n, p in names.items()},
                      "server": server_counts(sc.metrics_port), **counts.snapshot(),
                      "load_1m": os.getloadavg()[0]}
            series.append(sample)
            print(json.dumps({"t_s": sample["t_s"], "rss_mib": {n: (m or {}).get("VmRSS")
                                                                for n, m in sample["rss"].items()},
                              "server": sample["server"], "hostile_sent": sample["hostile_sent"],
                              "reloads": sample["reloads"]}), flush=True)
            if now >= end:
                break
            time.sleep(min(args.sample_every_s, max(0.0, end - time.monotonic())))
        stop.set()
        for th in threads:
            th.join(timeout=120)
        final = {"t_s": round(time.monotonic() - t0, 1), "rss": {n: proc_memory(p) for n, p in names.items()},
                 "server": server_counts(sc.metrics_port), **counts.snapshot()}
        with HelpClient(sc.grpc_address, deadline_s=10.0) as client:
            healthy = bool(client.model_info().version)
        log_errors = [e for e in sc.log if e.get("level") in ("ERROR", "CRITICAL")][:20]
        workers = {n: p for n, p in names.items() if n != "parent"}
        gc_probe = {n: gc_probe_worker(p, tmp) for n, p in workers.items()} if args.gc_probe else None
    return {"model": str(model), "data": "synthetic_replay_dataset(24, seed=0, 20-40 steps, 64 action "
            "tokens, top-K payloads): bench/fleet.py's fixture", "pids": names, "rss_at_start": rss0,
            "series": series, "after_drain": final, "reload_rss": counts.reload_rss,
            "reload_step_mib": reload_steps(counts.reload_rss, list(names)),
            "hostile_fail_open": counts.hostile.fail_open,
            "hostile_hangs": counts.hostile.hangs, "harness_errors": counts.errors[:50],
            "harness_error_count": len(counts.errors), "healthy_after": healthy,
            "sidecar_error_log_lines": log_errors, "gc_probe": gc_probe,
            "verdict": verdict(series, list(names), args.warmup_s, args.duration_s)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--duration-s", type=float, default=3600.0)
    p.add_argument("--reload-every-s", type=float, default=90.0)
    p.add_argument("--sample-every-s", type=float, default=30.0)
    p.add_argument("--warmup-s", type=float, default=300.0, help="RSS after warm-up: the first sample "
                   "at or after this (mixed traffic and reloads before it)")
    p.add_argument("--robots", type=int, default=16, help="good robots at 10 Hz (half unary, half stream)")
    p.add_argument("--chunk-s", type=float, default=300.0, help="seconds per good fleet run")
    p.add_argument("--hostile-rate", type=float, default=30.0, help="hostile requests per second")
    p.add_argument("--workers", type=int, default=0, help="sidecar workers (0: one per core)")
    p.add_argument("--malloc-arenas", type=int, help="the sidecar's --malloc-arenas (0: glibc's "
                   "default; without it, the sidecar's default)")
    p.add_argument("--gc-probe", action="store_true", help="after the last sample, in each worker (gdb): "
                   "a full gc.collect() with live Scorers counted, then malloc_trim(0), RSS after each")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "soak.json"))
    a = p.parse_args(argv)
    argv = argv if argv is not None else sys.argv[1:]
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    load_before = os.getloadavg()
    body = run(a)
    result = {"benchmark": "soak", "command": " ".join(["python", "bench/soak.py", *argv]),
              "started_utc": started, "machine": {**machine(), "load_average_before": load_before,
                                                  "load_average_after": os.getloadavg()},
              "settings": {k: v for k, v in vars(a).items() if k != "out"} | {
                  "transports": "grpc unary + stream (half the robots each)", "rate_hz": 10.0,
                  "oversize_every": OVERSIZE_EVERY, "sidecar": "insight serve (child), shipped model"},
              "rule": {"rss_after_warmup": "first sample at or after warmup_s",
                       "growth_pct": "100 * (end / after_warmup - 1), VmRSS",
                       "slope": "least squares of VmRSS (MiB) on time (h), samples at t >= duration_s / 2",
                       "growth_stopped": f"last-half slope <= {STOPPED_MIB_PER_H} MiB/h",
                       "within_target": f"growth_pct <= {TARGET_GROWTH_PCT} (the issue's target)"},
              **body}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(to_json(result))
    print(json.dumps({"verdict": result["verdict"], "after_drain": {k: result["after_drain"][k] for k in (
        "server", "good", "hostile_sent", "reloads")}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
