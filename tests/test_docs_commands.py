"""The front door cannot rot: the README's tour runs as written, and every documented command parses.

The tour itself is run by tests/readme_tour.py (from the README text, against a real sidecar on
port 0): here in this environment, and once in a fresh venv set up with the README's own
set-up command.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import venv
from pathlib import Path

import pytest

from insight_cli.main import COMMANDS, build_parser, missing_module
from tests.readme_tour import FENCE, README, ROOT, run_tour

DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]


def test_readme_is_a_short_front_door() -> None:
    assert len(README.read_text().splitlines()) <= 200


def torch_command() -> str:
    """The README's one PyTorch instruction (the CPU build, the pinned version)."""
    lines = (line.strip() for line in README.read_text().splitlines())
    return next(line for line in lines if line.startswith("pip install torch=="))


def test_readme_test_command_is_what_ci_runs() -> None:
    """CI runs the README's test command with `--heavy`, and it installs torch as the README says."""
    ci = (ROOT / ".ci" / "run").read_text()
    lines = README.read_text().splitlines()
    command = next(line for line in lines if line.startswith("pip install -q torch=="))
    assert f"{command} --heavy" in ci.splitlines()
    assert command.startswith(torch_command().replace("pip install", "pip install -q", 1) + " && ")
    assert "--index-url https://download.pytorch.org/whl/cpu" in torch_command()


def check_tour_outputs(outputs: list[str]) -> None:
    info, online, offline, metrics = outputs
    assert json.loads(info)["kind"] == "strong"
    online_rows = [json.loads(r) for r in online.splitlines()]
    offline_rows = [json.loads(r) for r in offline.splitlines()]
    # what the README says: the first two steps proceed, the last two ask for help, offline alike
    assert [r["help"] for r in online_rows] == [False, False, True, True]
    assert [r["help"] for r in offline_rows] == [r["help"] for r in online_rows]
    assert [r["reason"] for r in online_rows] == ["model"] * 4
    assert sum(float(line.split()[-1]) for line in metrics.splitlines()) == 4


@pytest.mark.slow
def test_readme_tour_runs_as_written(tmp_path: Path) -> None:
    check_tour_outputs(run_tour(tmp_path))


def setup_command() -> str:
    """The README's serve set-up command, without its `&& insight serve`."""
    text = README.read_text()
    section = text[text.index("## Set-up"):]
    first = FENCE.findall(section)[0][1].strip()
    command, _, serve = first.partition(" && ")
    assert serve == "insight serve" and command.startswith("pip install"), first
    return command


@pytest.mark.slow
@pytest.mark.heavy
def test_readme_setup_then_tour_in_a_fresh_venv(tmp_path: Path) -> None:
    """A venv with nothing in it, the README's PyTorch line and set-up command, then the tour with
    its `insight`.

    The venv and its torch are made once and reused
    ($INSIGHT_README_VENV moves it); the set-up command runs every time, so the editable install
    is this tree's, with this tree's packages and entry point (a clone elsewhere, a moved module).
    """
    cache = Path.home() / ".cache" / "insight-tests" / "readme-venv"
    root = Path(os.environ.get("INSIGHT_README_VENV", cache))
    py = root / "bin" / "python"
    pip = f"{py} -m pip install -q --disable-pip-version-check"
    if not py.exists():
        venv.create(root, with_pip=True, clear=True)
        subprocess.run(torch_command().replace("pip install", pip, 1), shell=True, check=True, timeout=900)
    command = setup_command().replace("pip install", pip, 1)
    subprocess.run(command, shell=True, check=True, cwd=ROOT, timeout=900)
    done = subprocess.run([str(py), str(ROOT / "tests" / "readme_tour.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    check_tour_outputs(json.loads(done.stdout))


def documented_commands() -> list[tuple[str, str]]:
    """(document, command line) for every `insight ...` line of a bash/text block in the docs."""
    found = []
    for doc in DOCS:
        for _, body in FENCE.findall(doc.read_text()):
            # a trailing backslash or an indented line continues the line before
            for line in re.sub(r"\\?\n\s+", " ", body.replace("\\\n", " ")).splitlines():
                line = line.split("  #")[0].strip()
                if line.startswith("insight ") and "=" not in line.split()[1]:
                    found.append((doc.relative_to(ROOT).as_posix(), line))
    return found


def as_argv(line: str, optionals: bool) -> list[str]:
    """A usage line as one concrete invocation: with or without its [--flag ...] parts, a|b -> a.

    Bracketed prose (`[all training options]`) and `...` are dropped either way.
    """
    inner = r"\[([^\[\]]*)\]"
    while re.search(inner, line):
        line = re.sub(inner, lambda m: f" {m[1]} " if optionals and m[1].lstrip()[:1] == "-" else " ", line)
    return [word.split("|")[0] for word in shlex.split(line)[1:] if word != "..."]


@pytest.mark.parametrize(("doc", "line"), documented_commands())
def test_documented_command_parses(doc: str, line: str) -> None:
    """Every flag and sub-command the docs show exists (parsed by the real parser, not run)."""
    command = next(c for c in COMMANDS if c.name == as_argv(line, False)[0])
    if missing_module(command.extra):
        pytest.skip(f"the '{command.extra}' extra is not installed")
    for optionals in (False, True):
        argv = as_argv(line, optionals)
        try:
            build_parser(load={command.name}).parse_args(argv)
        except SystemExit as e:
            pytest.fail(f"{doc}: `{line}` does not parse as {argv} (exit {e.code})")


def test_docs_show_commands() -> None:
    assert len(documented_commands()) >= 20
