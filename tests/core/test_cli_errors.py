"""Every `insight` error is one line on stderr naming the field, exit status 2, no traceback.

Each row runs a bad invocation as a user would (a subprocess of the installed CLI), in a temp
folder holding the bad input files. The server rows bind their ports for real: a plain TCP
socket on 127.0.0.1 holds the port that the sidecar is then asked to listen on.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import venv
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
# Quiet sidecar flags: no listener but the one under test, and only error logs.
QUIET = ["--log-level", "ERROR", "--log-format", "text"]
NO_LISTENERS = ["--grpc-address", "none", "--zenoh-endpoint", "none", "--metrics-address", "none"]

# (id, argv with {busy} = a port something already listens on, a text the one line must contain)
CASES = [
    # client score: a features file of strings
    ("client-string-array", ["client", "score", "--features", "strings.npz"], "--features['a']"),
    # client score: a zero, negative, NaN or non-numeric deadline
    ("client-timeout-0", ["client", "score", "--features", "ok.npz", "--timeout", "0"], "--timeout"),
    ("client-timeout-neg", ["client", "score", "--features", "ok.npz", "--timeout", "-1"], "--timeout"),
    ("client-timeout-nan", ["client", "score", "--features", "ok.npz", "--timeout", "nan"], "--timeout"),
    ("client-timeout-text", ["client", "score", "--features", "ok.npz", "--timeout", "1s"], "--timeout"),
    ("client-info-timeout-0", ["client", "info", "--timeout", "0"], "--timeout"),
    # --transport zenoh given a gRPC host:port
    ("zenoh-host-port", ["client", "score", "--features", "ok.npz", "--transport", "zenoh",
                         "--address", "127.0.0.1:7447"], "--address"),
    # --end is an EndEpisode call: gRPC only
    ("zenoh-end", ["client", "score", "--features", "ok.npz", "--transport", "zenoh",
                   "--address", "tcp/127.0.0.1:7447", "--end", "success"], "--end"),
    # gRPC addresses: port out of range, no port
    ("client-port-range", ["client", "score", "--features", "ok.npz", "--address", "127.0.0.1:99999"],
     "--address"),
    ("client-no-port", ["client", "info", "--address", "localhost"], "--address"),
    # an empty npz, a text file named .npz, a missing file (both scorers read files alike)
    ("client-empty-npz", ["client", "score", "--features", "empty.npz"], "--features"),
    ("client-text-npz", ["client", "score", "--features", "text.npz"], "not a zip"),
    ("client-missing-npz", ["client", "score", "--features", "missing.npz"], "--features"),
    ("client-object-npz", ["client", "score", "--features", "object.npz"], "--features"),
    ("score-empty-npz", ["score", "--features", "empty.npz"], "--features"),
    ("score-text-npz", ["score", "--features", "text.npz"], "not a zip"),
    ("score-string-array", ["score", "--features", "strings.npz"], "--features['a']"),
    # features: --out into a missing folder, --logits without `logits`, a text file
    ("features-out-missing-dir", ["features", "--logits", "logits.npz", "--out", "nope/out.npz"], "--out"),
    ("features-no-logits-key", ["features", "--logits", "ok.npz", "--out", "out.npz"], "--logits"),
    ("features-text-npz", ["features", "--logits", "text.npz", "--out", "out.npz"], "--logits"),
    # argparse's own errors: one line too, not the usage block
    ("missing-required", ["client", "score"], "--features"),
    ("unknown-command", ["bogus"], "COMMAND"),
    ("bad-choice", ["client", "score", "--features", "ok.npz", "--transport", "udp"], "--transport"),
    # serve: a gRPC or metrics port out of range is refused, not bound at random
    ("serve-grpc-port-range", ["serve", "--grpc-address", "127.0.0.1:99999", *QUIET], "grpc_address"),
    ("serve-metrics-port-range", ["serve", "--metrics-address", "127.0.0.1:70000", *QUIET],
     "metrics_address"),
    ("serve-bad-int", ["serve", "--max-batch", "many", *QUIET], "--max-batch"),
    ("serve-missing-model", ["serve", "--model", "no-such-ckpt", *NO_LISTENERS, *QUIET], "model"),
    # serve: ports already in use, a bad Zenoh endpoint
    ("serve-grpc-port-in-use", ["serve", *NO_LISTENERS[2:], "--grpc-address", "127.0.0.1:{busy}", *QUIET],
     "grpc_address"),
    ("serve-metrics-port-in-use", ["serve", "--grpc-address", "none", "--zenoh-endpoint", "none",
                                   "--metrics-address", "127.0.0.1:{busy}", *QUIET], "metrics_address"),
    ("serve-zenoh-port-in-use", ["serve", "--grpc-address", "none", "--metrics-address", "none",
                                 "--zenoh-endpoint", "tcp/127.0.0.1:{busy}", *QUIET], "zenoh_endpoint"),
    ("serve-zenoh-bad-endpoint", ["serve", "--grpc-address", "none", "--metrics-address", "none",
                                  "--zenoh-endpoint", "bogus", *QUIET], "zenoh_endpoint"),
]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("bad-inputs")
    rng = np.random.default_rng(0)
    steps = np.column_stack([rng.uniform(0, 1, 10), rng.uniform(0.1, 1, 10), rng.uniform(0, 3, 10),
                             -rng.uniform(0, 3, 10)]).astype(np.float32)
    np.savez(d / "ok.npz", step_000=steps)
    np.savez(d / "strings.npz", a=np.array(["x", "y"]))
    np.savez(d / "empty.npz")
    np.savez(d / "logits.npz", logits=rng.normal(0, 3, (12, 64)).astype(np.float32))
    np.savez(d / "object.npz", a=np.array([{"x": 1}], dtype=object))  # only np.load would unpickle it
    (d / "text.npz").write_text("hello\n")
    return d


@pytest.fixture(scope="module")
def busy_port() -> Iterator[int]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def insight(argv: list[str], cwd: Path, exe: list[str] | None = None) -> subprocess.CompletedProcess[str]:
    cmd = exe or [sys.executable, "-m", "insight_cli.main"]
    return subprocess.run([*cmd, *argv], capture_output=True, text=True, timeout=120, cwd=cwd)


def assert_one_line_error(done: subprocess.CompletedProcess[str], names: str) -> None:
    lines = done.stderr.splitlines()
    assert "Traceback" not in done.stderr, done.stderr
    assert len(lines) == 1, done.stderr
    assert names in lines[0], lines[0]
    assert done.returncode == 2, (done.returncode, done.stderr)


@pytest.mark.parametrize(
    ("argv", "names"),
    [pytest.param(argv, names, id=case) for case, argv, names in CASES],
)
def test_bad_invocation_is_one_line_exit_2(argv: list[str], names: str, inputs: Path, busy_port: int) -> None:
    done = insight([a.replace("{busy}", str(busy_port)) for a in argv], inputs)
    assert_one_line_error(done, names)


def test_case_count() -> None:
    assert len(CASES) == len({c for c, _, _ in CASES}) == 31


@pytest.mark.parametrize("argv", [
    ["client", "score", "--features", "ok.npz", "--address", "127.0.0.1:{free}"],
    ["client", "score", "--features", "ok.npz", "--transport", "stream", "--address", "127.0.0.1:{free}"],
    ["client", "score", "--features", "ok.npz", "--transport", "zenoh", "--timeout", "1",
     "--address", "tcp/127.0.0.1:{free}"],
    ["client", "info", "--address", "127.0.0.1:{free}"],
], ids=["score", "stream", "zenoh", "info"])
def test_no_sidecar_is_one_line_with_a_hint(argv: list[str], inputs: Path) -> None:
    """Nothing listens at the address: one line naming it and hinting at `insight serve`, exit 2."""
    with socket.socket() as s:  # a port that was free a moment ago; nothing listens on it
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    argv = [a.replace("{free}", str(free)) for a in argv]
    done = insight(argv, inputs)
    assert_one_line_error(done, f"--address: expected a running sidecar at {argv[-1]}")
    assert "is `insight serve` running there?" in done.stderr, done.stderr


@pytest.fixture(scope="module")
def client_only(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A venv with the project and only its base dependencies: grpcio, protobuf, numpy."""
    env_dir = tmp_path_factory.mktemp("client-only") / "venv"
    venv.create(env_dir, with_pip=True)
    pip = [str(env_dir / "bin" / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    subprocess.run([*pip, "--no-deps", str(ROOT)], check=True, timeout=600)
    subprocess.run([*pip, "grpcio", "protobuf", "numpy"], check=True, timeout=600)
    return env_dir / "bin" / "insight"


@pytest.mark.slow
def test_client_only_install(client_only: Path, inputs: Path) -> None:
    # zenoh is not in the base install: one line naming what to install
    done = insight(["client", "score", "--features", "ok.npz", "--transport", "zenoh",
                    "--address", "tcp/127.0.0.1:7447"], inputs, [str(client_only)])
    assert_one_line_error(done, "eclipse-zenoh")
    # server commands name the server extra, not a missing module of the train extra's
    done = insight(["serve"], inputs, [str(client_only)])
    assert_one_line_error(done, "pip install 'insight-sidecar[server]'")
    # the listing marks every command whose extra is missing, and only those
    listing = insight(["--help"], inputs, [str(client_only)])
    assert listing.returncode == 0, listing.stderr
    from insight_cli.main import COMMANDS

    assert listing.stdout.count("(unavailable: needs the") == len(COMMANDS) - 1, listing.stdout
    client = [line for line in listing.stdout.splitlines() if line.split()[:1] == ["client"]]
    assert client == ["    client      talk to a running sidecar"], listing.stdout
