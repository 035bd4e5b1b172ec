"""`insight --help` imports no command module: no torch, scipy, grpc or zenoh at start-up.

Checked on what a fresh process has imported (sys.modules), never on a time: the times are in
bench/results/cli_startup.json (`python bench/cli_startup.py`).
"""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from insight_cli.main import COMMANDS, build_parser, missing_module

HEAVY = ("torch", "scipy", "grpc", "zenoh", "pyarrow", "prometheus_client")
# Runs the entry point in-process and prints which heavy modules it left behind.
PROBE = (
    "import sys\n"
    "from insight_cli.main import main\n"
    "try:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n    assert e.code in (0, None), e.code\n"
    f"print('LOADED', ','.join(m for m in {HEAVY!r} if m in sys.modules))\n"
)


def loaded_after(*argv: str) -> list[str]:
    done = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: insight"), done.stdout
    return [m for m in done.stdout.rsplit("LOADED", 1)[1].strip().split(",") if m]


def test_insight_help_imports_no_heavy_module() -> None:
    assert loaded_after("--help") == []


# A command's own --help imports its module, whose heavy imports wait for the handler.
@pytest.mark.parametrize("command", [c.name for c in COMMANDS])
def test_command_help_does_not_import_torch(command: str) -> None:
    assert "torch" not in loaded_after(command, "--help")


def test_listing_help_equals_each_commands_own() -> None:
    """The one-line summaries in COMMANDS are the ones the command modules register."""
    available = {c.name: c.help for c in COMMANDS if missing_module(c.extra) is None}
    full = build_parser(load=set(available))
    sub = next(a for a in full._actions if isinstance(a, argparse._SubParsersAction))
    own = {a.dest: a.help for a in sub._choices_actions if a.dest in available}
    assert own == available
    assert all(sub.choices[name].get_default("placeholder") is None for name in available)
