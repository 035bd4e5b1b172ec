"""`insight`: the command-line entry point. Each command module adds its own sub-parser.

Modules are imported only to register their arguments; heavy imports happen inside the
handlers where they can. A module whose import needs an extra that is not installed (a robot
with only the client, say) is listed as unavailable with the install line, and every other
command keeps working.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from insight_core.errors import InsightError

# (module, the commands it adds, the extra it needs)
COMMAND_MODULES = (
    ("insight_core.cli.checkpoint", ("checkpoint",), "train"),
    ("insight_core.cli.score", ("score",), "train"),
    ("insight_core.cli.features", ("features",), "train"),
    ("insight_core.cli.dataset", ("dataset",), "train"),
    ("insight_core.cli.train", ("train",), "train"),
    ("insight_core.cli.evaluate", ("evaluate", "report"), "train"),
    ("insight_server.cli_serve", ("serve",), "server"),
    ("insight_server.cli_fleet", ("fleet",), "server"),
    ("insight_client.cli", ("client",), "client"),
    ("insight_client.openpi_cli", ("openpi-serve",), "openpi"),
    ("insight_client.demo_cli", ("demo",), "sim,openpi"),
    ("insight_sim.cli", ("sim",), "sim"),
)


def _unavailable(commands: Sequence[str], extra: str, missing: str | None) -> object:
    hint = f"pip install 'insight-sidecar[{extra}]'"

    def run(args: argparse.Namespace) -> int:
        print(f"insight {args.command}: needs the '{extra}' extra ({missing} is not installed): {hint}",
              file=sys.stderr)
        return 2

    return run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="insight", description="INSIGHT help triggers for robot policies")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, commands, extra in COMMAND_MODULES:
        try:
            importlib.import_module(name).add_parser(sub)
        except ImportError as e:  # an optional extra is missing: say so instead of failing
            run = _unavailable(commands, extra, e.name)
            for command in (c for c in commands if c not in sub.choices):
                # prefix_chars "\0": every argument, options included, lands in `rest`.
                p = sub.add_parser(command, help=f"(unavailable: needs the '{extra}' extra)",
                                   add_help=False, prefix_chars="\0")
                p.add_argument("rest", nargs=argparse.REMAINDER)
                p.set_defaults(func=run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InsightError as e:
        print(f"insight {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:  # a handler's lazy import of an extra that is not installed
        extra = next((x for _, cmds, x in COMMAND_MODULES if args.command in cmds), "dev")
        return _unavailable((args.command,), extra, e.name)(args)


if __name__ == "__main__":
    sys.exit(main())
