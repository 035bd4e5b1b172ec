"""Scale-out benchmark: one replica beside two behind nginx (grpc_pass), a replica killed, one
added, and the episode state's own cost per step, in one run.

    python bench/scale.py [--robots 30] [--rate 10] [--duration 15] [--old-commit 9d286d0]
                          [--out bench/results/scale.json]

Every sidecar serves the shipped model (eager runtime, `--workers 2`, keep-warm off) with one
`--state-key-file`; the load is the fleet simulator (`insight fleet`, a process of its own:
control-loop robots at a fixed rate, unary gRPC, StartEpisode/EndEpisode) at the same offered
load in every run. Runs, in order:

- `old_engine` and `one_replica`, interleaved, two rounds each: the engine before the stateless
  episodes (commit `--old-commit`, extracted with `git archive` into a temporary folder: its
  in-memory sessions) and this one, one replica each, robots straight to it;
- `one_replica_nginx`: the same replica behind nginx (the proxy's own cost);
- `two_replicas_nginx`: two replicas behind nginx,
  every call balanced (deploy/nginx/grpc-proxy.conf rendered by deploy/nginx/render.py);
- `kill`: two replicas behind nginx, one killed (SIGKILL to its supervisor and workers) a third
  into the run: the steps lost, by cause, beside the steps in flight when it died (Little's law
  on the undisturbed two-replica run: its rate times its mean latency, half on each replica);
- `added_replica`: the survivor alone behind nginx, a third replica started during the run and
  added to the upstream list (render + `nginx -s reload`): its share of the steps scored after.

The scoring core's own path per step, in-process for each engine (`ScoringCore.score_step`, no
gRPC and no load generator: the comparison least disturbed by a shared machine). The state's
cost: `StateKeys.seal`, `StateKeys.open` and `EpisodeState.after` (what a step adds
to scoring: open the state that came with it, compute the next, seal it) timed with timeit on a
context model's state (4 features, 10 steps in), beside the sidecar's own per-step time
(insight_score_duration_seconds, received to reply built) of the one-replica runs. Sidecars, nginx
and the load generator share the machine's cores, nothing pinned.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import platform
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import timeit
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from prometheus_client.parser import text_string_to_metric_families

from insight_core.research.datasets import write_dataset
from insight_core.research.synthetic import synthetic_replay_dataset
from insight_fleet.process import SidecarProcess, spawn_sidecar
from insight_server.episode_state import EpisodeState, StateKeys

ROOT = Path(__file__).resolve().parents[1]
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if os.access("/usr/sbin/nginx", os.X_OK) else None)
FLAGS = ("--workers", "2", "--keep-warm-s", "0")


def machine() -> dict:
    info = {"cpus": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
            "load_average_1m_before": os.getloadavg()[0]}
    with contextlib.suppress(OSError, subprocess.CalledProcessError):
        text = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
        flags = fields.get("Flags", "").split()
        info["model_name"] = fields.get("Model name", "").strip()
        info["isa"] = {"avx2": "avx2" in flags,
                       "avx512": sorted(f for f in flags if f.startswith("avx512")),
                       "amx": sorted(f for f in flags if f.startswith("amx"))}
    return info


def state_cost(number: int = 20000, repeat: int = 5) -> dict:
    """Microseconds per call of seal, open and after (the best of `repeat` timeit runs)."""
    keys = StateKeys(secrets.token_bytes(32))
    rng = np.random.default_rng(0)
    feats = np.stack([rng.gamma(2, .5, 30), rng.uniform(.05, 1, 30), rng.gamma(2, .7, 30),
                      -rng.gamma(1.5, .8, 30)], axis=1).astype(np.float32)  # (30, 4)
    state = EpisodeState()
    for i in range(10):
        state = state.after(i, i % 3 == 0, 0.4, None, feats)
    robot, episode = "sim-robot-0001", "replay-0001-r1-c0"
    blob = keys.seal(state, robot, episode)

    def best(fn) -> float:
        return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6

    seal = best(lambda: keys.seal(state, robot, episode))
    open_ = best(lambda: keys.open(blob, robot, episode, 10))
    after = best(lambda: state.after(10, True, 0.4, None, feats))
    return {"state_bytes": len(blob), "context_features": len(state.prev_mean), "iterations": number,
            "repeat": repeat, "seal_us": seal, "open_us": open_, "after_us": after,
            "per_step_us": seal + open_ + after}


# The scoring core's own path per step, in-process (no gRPC, no load generator), for whichever
# engine is importable: ScoringCore.score_step on 10-step episodes of 30-token feature steps, one
# thread, keep-warm off; the new engine carries each reply's episode_state to the next step.
CORE_SCRIPT = r"""
import inspect, json, time
import numpy as np, torch
from prometheus_client import CollectorRegistry
from insight_core.default_model import default_model_path
from insight_core.scoring import Scorer
from insight_server.prometheus import Metrics
from insight_server.model_holder import ModelHolder
from insight_server.payload import StepInput
from insight_server.config import CoreConfig
from insight_server.service import ScoringCore
torch.set_num_threads(1)
scorer = Scorer.from_checkpoint(default_model_path(), "eager")
metrics = Metrics(CollectorRegistry())
core = ScoringCore(ModelHolder(scorer, default_model_path(), metrics), metrics, CoreConfig(keep_warm_s=0))
stateless = "episode_state" in inspect.signature(StepInput).parameters
rng = np.random.default_rng(0)
steps = [np.stack([rng.gamma(2, .5, 30), rng.uniform(.05, 1, 30), rng.gamma(2, .7, 30),
                   -rng.gamma(1.5, .8, 30)], 1).astype(np.float32) for _ in range(10)]
times = []
for episode in range(60):
    state = b""
    for i, x in enumerate(steps):
        extra = {"episode_state": state} if stateless else {}
        step = StepInput("robot-1", f"episode-{episode}", i, "", False, "features", {"values": x}, **extra)
        t = time.perf_counter()
        result = core.score_step(step, "grpc", t, 1.0)
        times.append(time.perf_counter() - t)
        state = result.episode_state if stateless else b""
core.close()
ms = np.array(times[100:]) * 1e3
print(json.dumps({"steps": int(ms.size), "median_ms": float(np.median(ms)), "mean_ms": float(ms.mean())}))
"""


def core_path(tree: Path | None) -> dict:
    """CORE_SCRIPT's figures for this checkout (None) or the old engine's `tree`."""
    env, cwd = dict(os.environ), ROOT
    if tree is not None:
        links = tree / "links"
        if not links.exists():
            links.mkdir()
            (links / "insight_server").symlink_to(tree / "server")
            (links / "insight_client").symlink_to(tree / "client")
        env["PYTHONPATH"], cwd = f"{links}{os.pathsep}{tree}", tree
    done = subprocess.run([sys.executable, "-c", CORE_SCRIPT], cwd=cwd, env=env, capture_output=True,
                          text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def old_tree(commit: str, into: Path) -> Path:
    """The old engine's packages at `commit` (git archive: no worktree, nothing in .git changes)."""
    archive = subprocess.run(["git", "archive", commit, "insight_core", "server", "client", "insight_cli"],
                             cwd=ROOT, capture_output=True, check=True).stdout
    into.mkdir(parents=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def scrape(replica: SidecarProcess) -> dict:
    url = f"http://127.0.0.1:{replica.metrics_port}/metrics"
    text = urllib.request.urlopen(url, timeout=10).read().decode()
    out = {"steps": 0.0, "score_seconds_sum": 0.0, "score_count": 0.0, "episodes": 0.0}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            if s.name == "insight_steps_scored_total":
                out["steps"] += s.value
            elif s.name == "insight_score_duration_seconds_sum":
                out["score_seconds_sum"] += s.value
            elif s.name == "insight_score_duration_seconds_count":
                out["score_count"] += s.value
            elif s.name == "insight_episodes_total":
                out["episodes"] += s.value
    return out


def delta(after: dict, before: dict) -> dict:
    d = {k: after[k] - before[k] for k in after}
    d["score_ms_mean"] = d["score_seconds_sum"] / d["score_count"] * 1e3 if d["score_count"] else None
    return d


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _render():
    spec = importlib.util.spec_from_file_location("insight_nginx_render", ROOT / "deploy/nginx/render.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.render


class Nginx:
    """The shipped proxy config in the foreground, rendered for `servers`; `reload(servers)`."""

    def __init__(self, prefix: Path, servers: list[str]):
        self.prefix, self.listen = prefix, f"127.0.0.1:{_free_port()}"
        prefix.mkdir(parents=True, exist_ok=True)
        self._write(servers)
        self.proc = subprocess.Popen([NGINX, "-p", f"{prefix}/", "-c", "nginx.conf", "-e", "error.log",
                                      "-g", "daemon off;"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        end = time.monotonic() + 20
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", int(self.listen.rsplit(":", 1)[1]))) == 0:
                    return
            if self.proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"nginx did not start: {(prefix / 'error.log').read_text()[-1000:]}")
            time.sleep(0.05)

    def _write(self, servers: list[str]) -> None:
        (self.prefix / "nginx.conf").write_text(_render()(self.listen, servers))

    def reload(self, servers: list[str]) -> None:
        self._write(servers)
        self.proc.send_signal(signal.SIGHUP)

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


@contextlib.contextmanager
def nginx(prefix: Path, servers: list[str]) -> Iterator[Nginx]:
    proxy = Nginx(prefix, servers)
    try:
        yield proxy
    finally:
        proxy.close()


def start_fleet(address: str, data: str, robots: int, rate: float, duration: float,
                out: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "insight_cli.main", "fleet", "--address", address, "--data", data,
           "--robots", str(robots), "--rate", str(rate), "--duration", str(duration), "--timeout", "2",
           "--out", str(out)]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL)


def fleet(address: str, data: str, robots: int, rate: float, duration: float, out: Path) -> dict:
    proc = start_fleet(address, data, robots, rate, duration, out)
    if proc.wait(duration + 120) != 0:
        raise RuntimeError(f"insight fleet exited {proc.returncode}")
    return json.loads(out.read_text())


def summary(report: dict) -> dict:
    lat = report["latency_ms"]
    return {"offered_steps": report["offered_steps"], "completed_steps": report["completed_steps"],
            "steps_per_s": report["achieved_rate_hz"], "offered_rate_hz": report["offered_rate_hz"],
            "latency_ms": {"p50": lat["p50"], "p99": lat["p99"], "mean": lat["mean"]},
            "late_steps": report["late_steps"], "errors": report["errors"], "episodes": report["episodes"]}


def measured(name: str, replicas: list[SidecarProcess], address: str, args, data: str, tmp: Path) -> dict:
    """A warm-up, then the fixed load; the report and each replica's own counts over the run."""
    fleet(address, data, 5, args.rate, 3.0, tmp / f"{name}-warm.json")
    load = os.getloadavg()[0]
    before = [scrape(r) for r in replicas]
    report = fleet(address, data, args.robots, args.rate, args.duration, tmp / f"{name}.json")
    servers = [delta(scrape(r), b) for r, b in zip(replicas, before)]
    print(f"{name}: {summary(report)['steps_per_s']:.1f} steps/s, p50 {report['latency_ms']['p50']:.2f} ms, "
          f"p99 {report['latency_ms']['p99']:.2f} ms, errors {report['errors']}", file=sys.stderr)
    return {**summary(report), "load_average_1m_before": load, "replicas": servers}


def kill(replica: SidecarProcess) -> float:
    """SIGKILL to the supervisor and its workers; the time they were signalled."""
    t = time.monotonic()
    for pid in (replica.proc.pid, *replica.worker_pids):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    replica.proc.wait(10)
    return t


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=30)
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--old-commit", default="9d286d0", help="the engine before stateless episodes")
    parser.add_argument("--out", default=str(ROOT / "bench/results/scale.json"))
    args = parser.parse_args(argv)
    if NGINX is None:
        print("bench/scale.py needs nginx (apt-get install nginx)", file=sys.stderr)
        return 2
    os.environ["INSIGHT_RUNTIME"] = "eager"  # both engines, no compile at start
    command = "python bench/scale.py " + " ".join(argv if argv is not None else sys.argv[1:])
    result: dict = {"benchmark": "scale", "command": command.strip(),
                    "machine": machine(),
                    "note": "sidecars, nginx and the load generator share the machine's cores, nothing "
                            "pinned; taken while other work ran unless load_average_1m_before is near 0",
                    "load": {"robots": args.robots, "rate_hz": args.rate, "duration_s": args.duration,
                             "offered_steps_per_s": args.robots * args.rate, "transport": "grpc (unary)",
                             "call_deadline_s": 2.0},
                    "sidecar": {"model": "shipped default (context across steps)", "runtime": "eager",
                                "flags": list(FLAGS)}}
    result["state_cost"] = state_cost()
    print(f"state: {result['state_cost']}", file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="insight-scale-") as tmp_name:
        tmp = Path(tmp_name)
        data = str(write_dataset(tmp / "data", synthetic_replay_dataset(12, seed=0), overwrite=True))
        key = tmp / "state.key"
        key.write_bytes(secrets.token_bytes(32))
        flags = (*FLAGS, "--state-key-file", str(key))
        runs: dict = {}

        tree = old_tree(args.old_commit, tmp / "old")
        result["core_path"] = {"old_engine": [], "this_engine": [], "note": (
            "ScoringCore.score_step in-process, one thread, no gRPC: the old in-memory sessions "
            "beside the episode state carried in each step; two interleaved rounds each")}
        for _ in range(2):
            result["core_path"]["old_engine"].append(core_path(tree))
            result["core_path"]["this_engine"].append(core_path(None))
        print(f"core path: {result['core_path']}", file=sys.stderr)
        with spawn_sidecar(None, *FLAGS, v1_tree=tree) as old, spawn_sidecar(None, *flags) as one:
            # The engines interleaved, two rounds each, so that drift in the machine's load
            # shows up as a spread instead of as a difference between them.
            runs["old_engine"], runs["one_replica"] = [], []
            for n in (1, 2):
                runs["old_engine"].append({"commit": args.old_commit, **measured(
                    f"old_engine_{n}", [old], old.grpc_address, args, data, tmp)})
                runs["one_replica"].append(measured(f"one_replica_{n}", [one], one.grpc_address, args,
                                                    data, tmp))
            with nginx(tmp / "nginx-1", [one.grpc_address]) as proxy:
                runs["one_replica_nginx"] = measured("one_replica_nginx", [one], proxy.listen, args, data,
                                                     tmp)

        with spawn_sidecar(None, *flags) as a, spawn_sidecar(None, *flags) as b, \
                nginx(tmp / "nginx-2", [a.grpc_address, b.grpc_address]) as proxy:
            runs["two_replicas_nginx"] = measured("two_replicas_nginx", [a, b], proxy.listen, args, data, tmp)

            # The kill: a third into the run.
            out = tmp / "kill.json"
            load = os.getloadavg()[0]
            before_b = scrape(b)
            proc = start_fleet(proxy.listen, data, args.robots, args.rate, args.duration, out)
            time.sleep(args.duration / 3)
            kill(a)
            proc.wait(args.duration + 120)
            report = json.loads(out.read_text())
            s = summary(report)
            lost = report["offered_steps"] - report["completed_steps"]
            errors = report["errors"]
            in_flight_lost = errors.get("UNAVAILABLE", 0) + errors.get("DEADLINE_EXCEEDED", 0)
            # Little's law on the undisturbed two-replica run at the same load: steps in flight
            before_kill = runs["two_replicas_nginx"]
            in_flight = before_kill["steps_per_s"] * before_kill["latency_ms"]["mean"] / 1e3
            runs["kill"] = {**s, "load_average_1m_before": load, "killed_at_s": args.duration / 3,
                            "steps_lost": lost, "steps_lost_in_flight": in_flight_lost,
                            # The fleet generator keeps the last reply's state after a failed step;
                            # for a failed step 0 that is none, so the episode's later steps and
                            # its EndEpisode go without a state and are refused (state_missing).
                            "steps_refused_after_a_lost_first_step": errors.get("INVALID_ARGUMENT", 0),
                            "end_episodes_lost": sum(v for k, v in errors.items()
                                                     if k.startswith("EndEpisode:")),
                            "steps_in_flight_estimate_all_replicas": in_flight,
                            "steps_in_flight_estimate_killed_replica": in_flight / 2,
                            "survivor": delta(scrape(b), before_b)}
            print(f"kill: lost {lost}, in flight (estimate, both replicas) {in_flight:.1f}: "
                  f"{report['errors']}", file=sys.stderr)

            # The added replica: the survivor alone, a third started and added during the run.
            proxy.reload([b.grpc_address])
            time.sleep(1.0)
            duration = max(args.duration, 40.0)  # covers the new replica's start under load
            out = tmp / "added.json"
            load = os.getloadavg()[0]
            proc = start_fleet(proxy.listen, data, args.robots, args.rate, duration, out)
            t0 = time.monotonic()
            time.sleep(2.0)
            with spawn_sidecar(None, *flags) as c:
                before = [scrape(b), scrape(c)]
                proxy.reload([b.grpc_address, c.grpc_address])
                added_at = time.monotonic() - t0
                proc.wait(duration + 120)
                counts = [delta(scrape(b), before[0]), delta(scrape(c), before[1])]
                startup_s = c.started_s
            report = json.loads(out.read_text())
            share = counts[1]["steps"] / (counts[0]["steps"] + counts[1]["steps"])
            runs["added_replica"] = {**summary(report), "load_average_1m_before": load,
                                     "duration_s": duration, "added_at_s": added_at,
                                     "new_replica_startup_s": startup_s,
                                     "steps_after_added": {"survivor": counts[0]["steps"],
                                                           "new_replica": counts[1]["steps"]},
                                     "new_replica_share": share}
            print(f"added: share {share:.3f} after {added_at:.1f} s", file=sys.stderr)
        result["runs"] = runs

    one = float(np.mean([r["replicas"][0]["score_ms_mean"] for r in result["runs"]["one_replica"]]))
    result["state_cost"]["beside_server_time"] = {
        "server_ms_per_step_mean_one_replica": one,
        "state_share_of_server_time": result["state_cost"]["per_step_us"] / 1e3 / one if one else None,
        "note": "the old engine's in-memory session path is measured end to end in runs.old_engine, at "
                "the same load in the same run; the state's own cost is timed in-process above"}
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
