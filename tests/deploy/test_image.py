"""deploy/Dockerfile built and run, where no container registry or package index is reachable.

The base is made from Debian's packages (`debootstrap`, then `podman import`): one with Python for
the final stage, the same with g++ for the build stage, which compiles the shipped model with
AOTInductor into the image. Python packages come from wheels built on the host (`pip wheel`), and
the build runs with its network off. The image then runs as the pod does: read-only, as its
non-root user, /tmp a `noexec` tmpfs (Docker's `--tmpfs` default), no capabilities; it must answer
grpc.health.v1 SERVING (from the host and through the image's HEALTHCHECK), score steps with the
project's client, serve the `compiled` runtime with no compiler in it, and drain and exit 0 on
SIGTERM. Podman runs with `--runtime runc` and explicit ulimits (REFERENCE.md section 9).

The two bases are cached as tar files under ~/.cache/insight-tests/ keyed by their package lists,
and the wheels keyed by the project's requirements, so a rerun skips debootstrap and `pip wheel`;
podman's own layer cache skips the unchanged build steps. Skipped, saying why, without podman,
runc, debootstrap or root.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.heavy]

ROOT = Path(__file__).resolve().parents[2]
CACHE = Path.home() / ".cache" / "insight-tests"
SUITE = "bookworm"
BASE_PACKAGES = ("python3", "python3-venv", "ca-certificates")  # the final stage's base
BUILD_PACKAGES = ("g++",)  # added for the build stage (AOTInductor's compiler)
TORCH = "torch==2.13.0"  # deploy/Dockerfile's TORCH_VERSION; the host finds its CPU wheel locally
IMAGE = "localhost/insight-sidecar:test"
UID = 10001
PODMAN = ["podman", "--runtime", "runc"]
LIMITS = ["--ulimit", "nofile=1024:1024", "--ulimit", "nproc=1024:1024"]  # runc refuses without
COMPILERS = ("gcc", "g++", "cc", "c++", "clang", "clang++")
TIMINGS: dict[str, float | str] = {}  # what the run measured, printed at the end


def _tool(name: str) -> str | None:
    return shutil.which(name, path=os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/sbin"]))


def _missing() -> str | None:
    for tool, package in (("podman", "podman"), ("runc", "runc"), ("debootstrap", "debootstrap")):
        if _tool(tool) is None:
            return f"{tool} not installed (Debian package `{package}`; .ci/run installs it)"
    if os.geteuid() != 0:
        return "debootstrap and rootful podman need root"
    if sys.version_info[:2] != (3, 11):
        return "the wheels are built by this Python for the image's Python 3.11"
    return None


if (_why := _missing()) is not None:
    pytest.skip(_why, allow_module_level=True)
os.environ["PATH"] += os.pathsep + "/usr/sbin:/sbin"  # runc, debootstrap, chroot


def run(*cmd: str, timeout: float = 120, check: bool = True, **kw) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)
    if check and done.returncode != 0:
        raise AssertionError(f"{' '.join(cmd[:6])} ... exited {done.returncode}:\n"
                             f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return done


def _key(*parts: object) -> str:
    return hashlib.sha256(json.dumps(parts).encode()).hexdigest()[:12]


def _debian_bases() -> tuple[str, str]:
    """(final stage's base, build stage's base): podman images of a Debian minbase with
    BASE_PACKAGES, and of the same root with BUILD_PACKAGES added; one debootstrap makes both,
    their tars cached under CACHE, imported into podman once."""
    key = _key(SUITE, "minbase", BASE_PACKAGES, BUILD_PACKAGES)
    names = ("insight-debian-base", "insight-debian-build-base")
    tars = [CACHE / f"{name}-{key}.tar" for name in names]
    if not all(t.is_file() for t in tars):
        t0 = time.monotonic()
        CACHE.mkdir(parents=True, exist_ok=True)
        root = CACHE / f"debian-{key}.root"
        shutil.rmtree(root, ignore_errors=True)
        run("debootstrap", "--variant=minbase", f"--include={','.join(BASE_PACKAGES)}", SUITE, str(root),
            timeout=900)
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        for tar, extra in zip(tars, ((), BUILD_PACKAGES), strict=True):
            if extra:
                run("chroot", str(root), "apt-get", "install", "-y", "-qq", "--no-install-recommends", *extra,
                    timeout=600, env=env)
            run("chroot", str(root), "apt-get", "clean")
            part = tar.with_suffix(".part")
            run("tar", "-C", str(root), "--exclude=./var/lib/apt/lists/*", "-cf", str(part), ".",
                timeout=300)
            part.rename(tar)
        shutil.rmtree(root)
        TIMINGS["debootstrap and g++"] = round(time.monotonic() - t0, 1)
    tags = []
    for name, tar in zip(names, tars, strict=True):
        tags.append(tag := f"localhost/{name}:{key}")
        if run(*PODMAN, "image", "exists", tag, check=False).returncode != 0:
            with tar.open("rb") as f:
                run(*PODMAN, "import", "-", tag, stdin=f, timeout=300)
    return tags[0], tags[1]


def _requirements() -> list[str]:
    """What the Dockerfile's deps stage installs besides torch: deploy/requirements.py's list."""
    spec = importlib.util.spec_from_file_location("image_requirements", ROOT / "deploy" / "requirements.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.requirements(str(ROOT / "pyproject.toml"), module.IMAGE_EXTRAS)


def _wheelhouse() -> Path:
    """torch, every requirement and the build backend as wheels, cached by the requirement list."""
    reqs = [TORCH, "setuptools>=69", "wheel", *_requirements()]
    path = CACHE / f"wheelhouse-{_key(reqs, sys.version_info[:2])}"
    if not path.is_dir():
        t0 = time.monotonic()
        part = path.with_suffix(".part")
        shutil.rmtree(part, ignore_errors=True)
        run(sys.executable, "-m", "pip", "wheel", "-q", "--wheel-dir", str(part), *reqs, timeout=900)
        part.rename(path)
        TIMINGS["pip wheel"] = round(time.monotonic() - t0, 1)
    return path


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _context(into: Path, wheels: Path) -> Path:
    """The build context: the files of a clean clone (tracked, and untracked but not ignored, so
    work in progress is built too), with the wheels in deploy/wheelhouse/."""
    files = run("git", "ls-files", "-z", "--cached", "--others", "--exclude-standard", cwd=ROOT).stdout
    for rel in filter(None, files.split("\0")):
        if (ROOT / rel).is_file():
            _link_or_copy(ROOT / rel, into / rel)
    for whl in wheels.glob("*.whl"):
        _link_or_copy(whl, into / "deploy" / "wheelhouse" / whl.name)
    return into


@pytest.fixture(scope="module")
def image(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    t0 = time.monotonic()
    base, builder = _debian_bases()
    TIMINGS["bases"] = round(time.monotonic() - t0, 1)
    t1 = time.monotonic()
    wheels = _wheelhouse()
    context = _context(tmp_path_factory.mktemp("context"), wheels)
    TIMINGS["wheels and context"] = round(time.monotonic() - t1, 1)
    t2 = time.monotonic()
    build = run(*PODMAN, "build", "--network", "none", *LIMITS, "--format", "docker",
                "-f", "deploy/Dockerfile", "-t", IMAGE,
                "--build-arg", f"PYTHON_IMAGE={base}", "--build-arg", f"BUILD_IMAGE={builder}",
                "--build-arg", "PIP_NO_INDEX=1", str(context), timeout=1200, cwd=context)
    TIMINGS["podman build"] = round(time.monotonic() - t2, 1)
    (CACHE / "image-build.log").write_text(build.stdout + build.stderr)  # the last build's log
    if m := re.search(r"^compiled (\S+) in ([\d.]+) s$", build.stdout, re.M):
        TIMINGS["AOTInductor compile at build"] = float(m.group(2))
    TIMINGS["image size MB"] = round(int(run(*PODMAN, "image", "inspect", "--format", "{{.Size}}",
                                             IMAGE).stdout) / 1e6)
    yield IMAGE
    print("\nimage test:", json.dumps(TIMINGS))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def container(image: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    secrets = tmp_path_factory.mktemp("secrets")
    key = secrets / "state.key"
    key.write_bytes(os.urandom(32))
    key.chmod(0o644)  # read by the container's user
    grpc_port, metrics_port = _free_port(), _free_port()
    name = f"insight-image-test-{os.getpid()}"
    started = time.monotonic()
    run(*PODMAN, "run", "-d", "--name", name, *LIMITS, "--read-only",
        "--tmpfs", "/tmp:rw,noexec,nosuid,nodev", "--user", str(UID), "--cap-drop", "all",
        "--security-opt", "no-new-privileges",
        "-v", f"{key}:/etc/insight/state/state.key:ro",
        "-e", "INSIGHT_STATE_KEY_FILE=/etc/insight/state/state.key",
        "-e", "INSIGHT_ZENOH_ENDPOINT=none",
        # published on the host's loopback only, so gRPC and metrics go without TLS here
        "-e", "INSIGHT_ALLOW_INSECURE=grpc,metrics", "-e", "INSIGHT_LOG_FORMAT=json",
        "-p", f"127.0.0.1:{grpc_port}:50051", "-p", f"127.0.0.1:{metrics_port}:9464", image)
    try:
        address = f"127.0.0.1:{grpc_port}"
        deadline = time.monotonic() + 120
        while not _serving(address):
            state = run(*PODMAN, "inspect", "--format", "{{.State.Status}}", name).stdout.strip()
            assert state == "running", f"container {state}:\n{_logs(name)}"
            assert time.monotonic() < deadline, f"not SERVING after 120 s:\n{_logs(name)}"
            time.sleep(0.25)
        TIMINGS["start to SERVING s"] = round(time.monotonic() - started, 1)
        yield {"name": name, "address": address, "metrics": f"http://127.0.0.1:{metrics_port}/metrics"}
    finally:
        run(*PODMAN, "rm", "-f", "-t", "0", name, check=False)


def _serving(address: str) -> bool:
    from insight_server.probe import check

    with contextlib.redirect_stderr(io.StringIO()):  # its one line per refused try
        return check(address, timeout_s=1.0)


def _logs(name: str) -> str:
    done = run(*PODMAN, "logs", name, check=False)
    return done.stdout + done.stderr


def _records(name: str) -> list[dict]:
    return [json.loads(line) for line in _logs(name).splitlines() if line.startswith("{")]


def _insight(*args: str) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("insight")
    return run(*([exe] if exe else [sys.executable, "-m", "insight_cli.main"]), *args, timeout=60, cwd=ROOT)


def test_the_image_has_no_compiler_and_runs_as_its_user(image: str) -> None:
    done = run(*PODMAN, "run", "--rm", *LIMITS, "--read-only", "--entrypoint", "python", image, "-c",
               f"import os, shutil; print(os.getuid(), [c for c in {COMPILERS!r} if shutil.which(c)])")
    assert done.stdout.split() == [str(UID), "[]"], done.stdout
    inspect = json.loads(run(*PODMAN, "image", "inspect", image).stdout)[0]
    assert inspect["Config"]["User"] == str(UID) and inspect["Config"]["StopSignal"] == "SIGTERM"
    assert "insight_server.probe" in " ".join(inspect["Healthcheck"]["Test"])  # kept: --format docker


def test_healthy_from_the_host_and_through_its_own_healthcheck(container: dict) -> None:
    # The HEALTHCHECK (python -m insight_server.probe) run inside the read-only container.
    assert run(*PODMAN, "healthcheck", "run", container["name"], check=False).returncode == 0


def test_scores_steps_with_the_project_client_and_ends_the_episode(container: dict) -> None:
    done = _insight("client", "score", "--address", container["address"], "--features",
                    "examples/data/steps.npz", "--end", "success")
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    steps, summary = lines[:-1], lines[-1]["summary"]
    assert steps and all(s["reason"] != "fail_safe" and 0.0 <= s["probability"] <= 1.0 for s in steps)
    assert summary["steps"] == len(steps)
    text = urllib.request.urlopen(container["metrics"], timeout=5).read().decode()
    scored = sum(float(v) for v in re.findall(r"^insight_steps_scored_total\{[^}]*\} (\S+)$", text, re.M))
    assert scored == len(steps)


def test_serves_the_compiled_model_built_into_the_image(container: dict) -> None:
    info = json.loads(_insight("client", "info", "--address", container["address"]).stdout)
    assert info["runtime"] == "compiled", info  # what `insight client info` says it serves
    records = _records(container["name"])
    # ... and every worker (a new connection may reach either) logs the same at warm-up.
    warmed = [r for r in records if r.get("msg") == "model warmed up"]
    assert warmed and {r["runtime"] for r in warmed} == {"compiled"}, warmed
    assert {r["version"] for r in warmed} == {info["version"]}
    ready = [r for r in records if r.get("msg") == "model runtime ready"]
    assert ready and all(r["cached"] for r in ready)  # loaded from the image, not compiled at start
    assert not [r for r in records if r.get("level") == "WARNING" and "runtime" in r.get("msg", "")]
    TIMINGS["runtime"] = f"{warmed[0]['runtime']} ({info['version']}, load {ready[0]['startup_s']} s)"
    # ... and no compiler on the running container's PATH.
    done = run(*PODMAN, "exec", container["name"], "python", "-c",
               f"import shutil; print([c for c in {COMPILERS!r} if shutil.which(c)])")
    assert done.stdout.strip() == "[]"


def test_sigterm_drains_and_exits_zero(container: dict) -> None:
    name = container["name"]
    t0 = time.monotonic()
    run(*PODMAN, "stop", "-t", "30", name, timeout=60)  # the image's STOPSIGNAL, SIGTERM
    TIMINGS["SIGTERM to exit s"] = round(time.monotonic() - t0, 1)
    state = json.loads(run(*PODMAN, "inspect", name).stdout)[0]["State"]
    assert state["ExitCode"] == 0 and not state["OOMKilled"], _logs(name)
    assert "sidecar draining" in {r.get("msg") for r in _records(name)}, _logs(name)


def test_the_image_runs_the_desk_and_its_database_survives_a_new_container(image: str) -> None:
    """`insight desk serve` from the same image, read-only root, its SQLite file on a volume that
    the image's /var/lib/insight-desk (owned by the service user) seeds: a request raised in one
    container is still open in the next."""
    from tests.desk.deskutil import Http, body, new_id

    volume = f"insight-desk-test-{os.getpid()}"
    run(*PODMAN, "volume", "create", volume)
    rid = new_id()

    def desk(port: int) -> str:
        name = f"{volume}-{port}"
        run(*PODMAN, "run", "-d", "--name", name, *LIMITS, "--read-only", "--cap-drop", "all",
            "--security-opt", "no-new-privileges", "-v", f"{volume}:/var/lib/insight-desk",
            "-p", f"127.0.0.1:{port}:8470", "--entrypoint", "insight", image, "desk", "serve",
            "--host", "0.0.0.0", "--db", "sqlite:////var/lib/insight-desk/desk.sqlite3",
            # published on the host's loopback only, as the sidecar above
            "--allow-insecure")
        deadline = time.monotonic() + 60
        while True:
            try:
                if urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2).status == 200:
                    return name
            except OSError:
                pass
            state = run(*PODMAN, "inspect", "--format", "{{.State.Status}}", name).stdout.strip()
            assert state == "running", f"desk container {state}:\n{_logs(name)}"
            assert time.monotonic() < deadline, f"desk not ready after 60 s:\n{_logs(name)}"
            time.sleep(0.25)

    try:
        port = _free_port()
        first = desk(port)
        assert Http(f"http://127.0.0.1:{port}").put(rid, body(), token=None).status == 201
        run(*PODMAN, "stop", "-t", "10", first, timeout=60)
        assert json.loads(run(*PODMAN, "inspect", first).stdout)[0]["State"]["ExitCode"] == 0, _logs(first)
        port = _free_port()
        desk(port)
        got = Http(f"http://127.0.0.1:{port}").call("GET", f"/api/v1/requests/{rid}")
        assert got.status == 200 and got.json["state"] == "open", got.raw
    finally:
        for name in run(*PODMAN, "ps", "-aq", "--filter", f"name={volume}", check=False).stdout.split():
            run(*PODMAN, "rm", "-f", "-t", "0", name, check=False)
        run(*PODMAN, "volume", "rm", "-f", volume, check=False)
