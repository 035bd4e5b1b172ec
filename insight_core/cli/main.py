"""`insight`: the command-line entry point. Each command module adds its own sub-parser.

Modules are imported only to register their arguments; heavy imports happen inside the
handlers, so `insight --help` stays fast and works without the server extras.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from insight_core.errors import InsightError

COMMAND_MODULES = (
    "insight_core.cli.checkpoint",
    "insight_core.cli.score",
    "insight_core.cli.features",
    "insight_core.cli.dataset",
    "insight_core.cli.train",
    "insight_core.cli.evaluate",
    "insight_server.cli_serve",
    "insight_server.cli_fleet",
    "insight_client.cli",
    "insight_client.openpi_cli",
    "insight_client.demo_cli",
    "insight_sim.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="insight", description="INSIGHT help triggers for robot policies")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InsightError as e:
        print(f"insight {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
