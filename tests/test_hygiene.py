"""Project-wide rules: no pickle anywhere, a robot can import the client without torch, and the
tracked tree stays small."""

from __future__ import annotations

import re
import subprocess
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Patterns built by concatenation so this file does not match itself.
FORBIDDEN = [
    re.compile(r"\bimport " + "pickle" + r"\b"),
    re.compile(r"\bfrom " + "pickle" + r"\b"),
    re.compile("cloud" + "pickle"),
    re.compile("allow_" + r"pickle\s*=\s*True"),
    re.compile("weights_" + r"only\s*=\s*False"),
]
TORCH_LOAD = re.compile(r"torch\.load\(")
# Issue 33: a clone, a grep or a review is not drowned in results. Runs keep their summaries in git;
# bulky per-fold files and regenerable results stay out (.gitignore), and no file but the shipped
# checkpoint exceeds MAX_FILE_BYTES.
MAX_TRACKED_BYTES = 15 * 10**6
MAX_FILE_BYTES = 10**6  # any one tracked file but the shipped checkpoint (insight_core/default_checkpoint)
SHIPPED_CHECKPOINT = "insight_core/default_checkpoint/"


def _sources() -> list[Path]:
    tracked = subprocess.run(
        ["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True, check=True
    )
    return [ROOT / p for p in tracked.stdout.split()]


def test_no_pickle_anywhere() -> None:
    offenders = []
    for path in _sources():
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if any(p.search(line) for p in FORBIDDEN):
                offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
            if TORCH_LOAD.search(line) and "weights_only=True" not in line:
                offenders.append(f"{path.relative_to(ROOT)}:{n}: torch.load without weights_only=True")
    assert not offenders, "\n".join(offenders)


def test_the_tracked_tree_stays_small() -> None:
    """Everything `git ls-files` lists sums to at most 15 MB, and no file but the shipped checkpoint is
    over 1 MB: docs/results keeps what a reader reads (results.json, tables, figures), not per-fold
    predictions (docs/results/README.md)."""
    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
    sizes = {name: (ROOT / name).stat().st_size for name in tracked.stdout.decode().split("\0")
             if name and (ROOT / name).is_file()}  # a file deleted but not yet committed counts nothing
    too_big = [f"{n} ({b / 1e6:.2f} MB)" for n, b in sizes.items()
               if b > MAX_FILE_BYTES and not n.startswith(SHIPPED_CHECKPOINT)]
    assert not too_big, f"tracked files over {MAX_FILE_BYTES / 1e6:.0f} MB: {too_big}"
    total = sum(sizes.values())
    largest = sorted(sizes, key=sizes.get, reverse=True)[:10]
    assert total <= MAX_TRACKED_BYTES, (
        f"the tracked tree is {total / 1e6:.1f} MB, above {MAX_TRACKED_BYTES / 1e6:.0f} MB; largest: "
        + ", ".join(f"{name} ({sizes[name] / 1e6:.2f} MB)" for name in largest)
    )


@pytest.mark.slow
def test_client_imports_with_only_grpcio_protobuf_numpy(tmp_path: Path) -> None:
    """A fresh venv with the base dependencies only (no torch, scipy, zenoh, prometheus)."""
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    pip = [str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    subprocess.run([*pip, "--no-deps", str(ROOT)], check=True, timeout=600)
    subprocess.run([*pip, "grpcio", "protobuf", "numpy"], check=True, timeout=600)
    probe = (
        "import importlib.metadata as md, sys\n"
        "import insight_client, insight_core.contract, insight_core.errors\n"
        "import importlib, pkgutil\n"
        "for m in pkgutil.walk_packages(insight_client.__path__, 'insight_client.'):\n"
        "    if not m.name.split('.')[-1].startswith('_') or m.name.endswith('_pb2'):\n"
        "        importlib.import_module(m.name)\n"
        "heavy = ('torch', 'scipy', 'zenoh', 'prometheus_client', 'pyarrow')\n"
        "heavy = [m for m in heavy if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "installed = {d.metadata['Name'].lower() for d in md.distributions()}\n"
        "assert not installed & {'torch', 'scipy', 'eclipse-zenoh'}, installed\n"
        "print('ok', insight_client.__file__)\n"
    )
    done = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "site-packages/insight_client" in done.stdout
    installed = subprocess.run(
        [str(py), "-m", "pip", "list", "--format=freeze"], capture_output=True, text=True, check=True
    ).stdout.lower()
    assert "insight-sidecar" in installed
    site = next((env_dir / "lib").glob("python*/site-packages"))
    assert not (site / "server").exists() and not (site / "client").exists()

    # The CLI works there too: client commands run, the rest name the extra they need.
    cli = env_dir / "bin" / "insight"
    helped = subprocess.run([str(cli), "client", "score", "--help"], capture_output=True, text=True,
                            timeout=60)
    assert helped.returncode == 0 and "--address" in helped.stdout, helped.stderr
    train = ["train", "--supervision", "strong", "--data", "x", "--out", "y"]
    for command in (train, ["score", "--features", "x"]):
        done = subprocess.run([str(cli), *command], capture_output=True, text=True, timeout=60)
        assert done.returncode == 2, done.stdout + done.stderr
        assert "pip install 'insight-sidecar[train]'" in done.stderr and "Traceback" not in done.stderr
