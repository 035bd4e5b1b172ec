"""The front door cannot rot: the README's tour runs as written, and every documented command parses.

The tour is read from README.md itself (the bash blocks between `<!-- tour:begin` and
`<!-- tour:end -->`): its `insight serve` line becomes a real sidecar child on port 0, and the
other lines run in a shell, in a temp folder holding a copy of `examples/data/`, with the
README's default addresses replaced by the child's.
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from insight_core.cli.main import COMMANDS, build_parser, missing_module

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"```(bash|text)\n(.*?)```", re.S)


def tour_blocks() -> list[list[str]]:
    text = README.read_text()
    tour = text[text.index("<!-- tour:begin"):text.index("<!-- tour:end -->")]
    return [[line for line in body.splitlines() if line.strip()] for _, body in FENCE.findall(tour)]


def test_readme_is_a_short_front_door() -> None:
    assert len(README.read_text().splitlines()) <= 200


def test_readme_test_command_is_what_ci_runs() -> None:
    ci = (ROOT / ".ci" / "run").read_text()
    readme = README.read_text()
    command = next(line for line in readme.splitlines() if line.startswith("pip install -q torch=="))
    assert command in ci.splitlines()


@pytest.mark.slow
def test_readme_tour_runs_as_written(tmp_path: Path) -> None:
    from insight_server.process import spawn_sidecar

    (serve,), commands = tour_blocks()
    argv = shlex.split(serve)
    assert argv[:2] == ["insight", "serve"], serve
    shutil.copytree(ROOT / "examples" / "data", tmp_path / "examples" / "data")
    insight = shutil.which("insight") or f"{sys.executable} -m insight_core.cli.main"
    with spawn_sidecar(None, *argv[2:]) as sidecar:
        outputs = []
        for line in commands:
            line = line.replace("127.0.0.1:50051", sidecar.grpc_address)
            line = line.replace("127.0.0.1:9464", f"127.0.0.1:{sidecar.metrics_port}")
            line = re.sub(r"^insight ", f"{insight} ", line)
            done = subprocess.run(["bash", "-o", "pipefail", "-c", line], cwd=tmp_path,
                                  capture_output=True, text=True, timeout=120)
            assert done.returncode == 0, f"{line}\n{done.stderr}"
            outputs.append(done.stdout)
    info, online, offline, metrics = outputs
    assert json.loads(info)["kind"] == "strong"
    online_rows = [json.loads(r) for r in online.splitlines()]
    offline_rows = [json.loads(r) for r in offline.splitlines()]
    # what the README says: the first two steps proceed, the last two ask for help, offline alike
    assert [r["help"] for r in online_rows] == [False, False, True, True]
    assert [r["help"] for r in offline_rows] == [r["help"] for r in online_rows]
    assert [r["reason"] for r in online_rows] == ["model"] * 4
    assert sum(float(line.split()[-1]) for line in metrics.splitlines()) == 4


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
