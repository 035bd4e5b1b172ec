"""`insight demo [--episodes N]`: the whole loop on one machine, started and stopped here.

1. a sidecar (`insight serve`, the shipped default model unless `--model`);
2. the Meta-World action-token policy (`--policy DIR` from `insight sim build`; without it one is
   trained once with the benchmark's own configuration and seed, `insight_sim.build.BuildConfig()`,
   about 7 minutes on 2 cores, and cached) behind `HelpGatedPolicy` and the openpi-compatible
   websocket server, in this process;
3. the robot (`insight_sim.demo.robot`) on the real openpi-client in its own venv (numpy < 2,
   created once under `--robot-venv` from the package index), which drives the simulator,
   executes or withholds each chunk and reports each episode to the sidecar.
One JSON line per episode: episode, task, outcome, steps, help_steps, and the label comparison.
Needs a source checkout with the `sim`, `server` and `openpi` extras.
"""

from __future__ import annotations

import argparse
import atexit
import functools
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from insight_core.errors import InsightError

CACHE = Path.home() / ".cache" / "insight-demo"
ROOT = Path(__file__).resolve().parents[1]  # the source checkout
ROBOT_PACKAGES = ("openpi-client", "typing-extensions", "packaging", "numpy<2", "grpcio>=1.85.4",
                  "protobuf>=7.35.1,<8")
PROBE = ("import openpi_client.websocket_client_policy, metaworld, grpc, insight_sim.demo.robot, "
         "insight_client")
log = logging.getLogger(__name__)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="a sidecar, an openpi-style policy server and an openpi-client robot "
                                    "in Meta-World")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--setting", choices=["in_distribution", "shift", "ood"], default="in_distribution")
    p.add_argument("--mode", choices=["gate", "observe"], default="gate",
                   help="gate: withhold chunks that ask for help (a scripted expert stands in for the "
                        "person); observe: execute every chunk, only record the decisions")
    p.add_argument("--policy", default=None, help="policy folder from `insight sim build` (default: "
                   "train the benchmark's policy once into ~/.cache/insight-demo/policy-benchmark)")
    p.add_argument("--model", default=None, help="INSIGHT checkpoint (default: the shipped model)")
    p.add_argument("--robot-venv", default=str(CACHE / "robot-venv"))
    p.add_argument("--deadline", type=float, default=0.1, help="per-step sidecar deadline, seconds")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_demo)


@functools.cache
def robot_env() -> dict[str, str]:
    """The robot's environment: this checkout's packages first on its path.

    The robot venv is cached per user, and its editable install points at the checkout that
    created it; with this PYTHONPATH the robot runs the code of the checkout that runs the demo.
    """
    links = Path(tempfile.mkdtemp(prefix="insight-demo-path-"))
    atexit.register(shutil.rmtree, links, ignore_errors=True)
    for name, folder in (("insight_core", "insight_core"), ("insight_client", "client"),
                         ("insight_sim", "sim")):
        (links / name).symlink_to(ROOT / folder)
    path = [str(links), *filter(None, [os.environ.get("PYTHONPATH")])]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(path)}


def robot_python(venv_dir: Path) -> Path:
    """The robot venv's python, created and filled from the package index on first use."""
    import importlib.metadata as md
    import venv

    py = venv_dir / "bin" / "python"
    probe = [str(py), "-c", PROBE]
    if py.exists() and subprocess.run(probe, capture_output=True, env=robot_env()).returncode == 0:
        return py
    log.info("creating the robot venv (openpi-client, metaworld, numpy < 2) in %s", venv_dir)
    venv.create(venv_dir, with_pip=True, clear=True)
    pip = [str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    subprocess.run([*pip, *ROBOT_PACKAGES, f"metaworld=={md.version('metaworld')}"], check=True, timeout=1800)
    subprocess.run([*pip, "--no-deps", "-e", str(ROOT)], check=True, timeout=600)
    return py


def demo_policy(folder: str | None) -> Path:
    """`--policy`, or the benchmark-configured one (trained here on first use, then cached)."""
    if folder is not None:
        return Path(folder)
    from insight_sim.bc import POLICY_JSON
    from insight_sim.build import BuildConfig, build_policy

    path = CACHE / "policy-benchmark"
    if not (path / POLICY_JSON).exists():
        log.info("training the benchmark's policy into %s (once, about 7 minutes on 2 cores)", path)
        build_policy(BuildConfig(), path)
    return path


def _demo(args: argparse.Namespace) -> int:
    from insight_client.grpc_client import HelpClient
    from insight_client.openpi.policy import HelpGatedPolicy
    from insight_client.openpi.server import PolicyServer
    from insight_core.default_model import shipped_checkpoint
    from insight_fleet.process import spawn_sidecar
    from insight_sim.demo.policy import MetaWorldPolicy

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    model = args.model or shipped_checkpoint()
    if model is None:
        raise InsightError("--model", "a checkpoint (no shipped default model in this install)", None)
    if args.episodes < 1:
        raise InsightError("--episodes", "an integer >= 1", args.episodes)
    py = robot_python(Path(args.robot_venv))
    policy = MetaWorldPolicy(demo_policy(args.policy))
    with spawn_sidecar(model) as sidecar, \
            HelpClient(sidecar.grpc_address, deadline_s=args.deadline) as client:
        gated = HelpGatedPolicy(policy, client, robot_id="demo-robot")
        with PolicyServer(gated, "127.0.0.1", 0).running() as port:
            return _run_robot(py, port, sidecar.grpc_address, args)


def _run_robot(py: Path, port: int, sidecar: str, args: argparse.Namespace) -> int:
    cmd = [str(py), "-m", "insight_sim.demo.robot", "--port", str(port), "--sidecar", sidecar,
           "--episodes", str(args.episodes), "--setting", args.setting, "--mode", args.mode,
           "--seed", str(args.seed)]
    robot = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=robot_env())
    for line in robot.stdout:
        sys.stdout.write(line)
        sys.stdout.flush()
    return robot.wait()
