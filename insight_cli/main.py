"""`insight`: the command-line entry point.

`COMMANDS` below is all that `insight --help` needs: a command's module (and with it torch,
grpc or zenoh) is imported only when that command runs or prints its own help. Whether a
command's extra is installed is read from the import system without importing anything; a
command whose extra is missing is marked unavailable and, when run, names the install line.
Every error is one line on stderr with exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Collection, Sequence
from dataclasses import dataclass

from insight_core.errors import InsightError


@dataclass(frozen=True)
class Command:
    name: str  # as typed after `insight`
    module: str  # defines `add_parser(sub)`, which adds this command (and maybe its siblings)
    extra: str  # what it needs: a key of EXTRA_MODULES ("base": the plain install)
    help: str  # the one-line summary in `insight --help` (a test checks it equals the module's)


COMMANDS = (
    Command("checkpoint", "insight_cli.checkpoint", "train", "import and inspect model checkpoints"),
    Command("score", "insight_cli.score", "train", "score steps' features offline with a checkpoint"),
    Command("features", "insight_cli.features", "train",
            "turn dumped full-vocabulary logits into INSIGHT features"),
    Command("dataset", "insight_cli.dataset", "train",
            "rollout datasets: import/export the npz interchange, info"),
    Command("label", "insight_cli.label", "train", "strong step labels for a sidecar recording"),
    Command("promote", "insight_cli.promote", "train",
            "compare a candidate checkpoint with the baseline on recorded episodes; install it if no worse"),
    Command("train", "insight_cli.train", "train",
            "train a strong (step labels) or weak (episode outcomes) trigger"),
    Command("evaluate", "insight_cli.evaluate", "train",
            "the paper's protocol: k folds, INSIGHT vs CP, tables and figures"),
    Command("report", "insight_cli.evaluate", "train",
            "regenerate tables and figures from DIR/results.json"),
    Command("serve", "insight_cli.serve", "server",
            "run the sidecar service (gRPC, Zenoh, Prometheus /metrics)"),
    Command("fleet", "insight_cli.fleet", "server",
            "replay rollout episodes as N robots against a sidecar (open loop)"),
    Command("client", "insight_cli.client", "base", "talk to a running sidecar"),
    Command("openpi-serve", "insight_cli.openpi_serve", "openpi",
            "serve an openpi policy over websockets, gated by the sidecar"),
    Command("demo", "insight_cli.demo", "sim,openpi",
            "a sidecar, an openpi-style policy server and an openpi-client robot in Meta-World"),
    Command("sim", "insight_cli.sim", "sim", "Meta-World reference rollouts (FAST-tokenized policy)"),
    Command("desk", "insight_cli.desk", "desk", "the help desk: operators answer robots' help requests"),
)

_TRAIN = ("numpy", "torch", "scipy", "safetensors", "pyarrow", "tqdm", "matplotlib")
# The import names each extra of pyproject.toml brings (nested extras spelled out).
EXTRA_MODULES = {
    "base": ("numpy", "grpc", "google.protobuf"),
    "train": _TRAIN,
    "server": (*_TRAIN, "grpc", "prometheus_client", "zenoh", "grpc_health", "grpc_reflection"),
    "openpi": ("grpc", "websockets", "msgpack"),
    "sim": (*_TRAIN, "metaworld", "tokenizers"),
    "hf": ("transformers",),
    "desk": ("aiohttp", "psycopg", "prometheus_client"),
}


def missing_module(extra: str) -> str | None:
    """The first import name of `extra` ("a,b": both) that is not installed, or None."""
    for name in (m for x in extra.split(",") for m in EXTRA_MODULES[x]):
        try:
            if importlib.util.find_spec(name) is None:
                return name
        except (ImportError, ValueError):  # a parent package is missing or broken
            return name
    return None


def install_hint(extra: str) -> str:
    if extra == "base":
        return "pip install -e . (from a clone of the repository)"
    return " and ".join(f"pip install 'insight-sidecar[{x}]'" for x in extra.split(","))


def _extra_of(module: str | None, command: str) -> str:
    """The extra that brings `module` (a missing import), else the command's own."""
    top = (module or "").split(".")[0]
    own = next(c.extra for c in COMMANDS if c.name == command)
    if any(top == m.split(".")[0] for x in own.split(",") for m in EXTRA_MODULES[x]):
        return own
    return next((x for x, mods in EXTRA_MODULES.items() if top in {m.split(".")[0] for m in mods}), own)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2) instead of the usage block."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _unavailable(command: str, extra: str, missing: str) -> object:
    def run(args: argparse.Namespace) -> int:
        print(f"insight {command}: needs the '{extra}' extra ({missing} is not installed): "
              f"{install_hint(extra)}", file=sys.stderr)
        return 2

    return run


def build_parser(load: Collection[str] = ()) -> argparse.ArgumentParser:
    """The `insight` parser; only the commands named in `load` get their real sub-parsers.

    The others are placeholders with their one-line help that swallow their arguments, so that
    `insight --help` imports no command module at all.
    """
    parser = _Parser(prog="insight", description="INSIGHT help triggers for robot policies")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    modules = {c.module for c in COMMANDS if c.name in load}
    for c in COMMANDS:
        missing = missing_module(c.extra)
        if missing is None and c.module in modules:
            modules.discard(c.module)
            importlib.import_module(c.module).add_parser(sub)
        if c.name in sub.choices:
            continue
        text = c.help if missing is None else f"(unavailable: needs the '{c.extra}' extra) {c.help}"
        # prefix_chars "\0": every argument, options included, lands in `rest`.
        p = sub.add_parser(c.name, help=text, add_help=False, prefix_chars="\0")
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(func=_unavailable(c.name, c.extra, missing or "?"), placeholder=True)
    return parser


def _command_name(args: argparse.Namespace) -> str:
    """`insight client score`, say: the command and any sub-command the user chose."""
    subs = [v for k, v in vars(args).items() if k.endswith("_command") and isinstance(v, str)]
    return " ".join(["insight", args.command, *subs])


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)  # placeholders only: which command is it?
    if missing_module(next(c.extra for c in COMMANDS if c.name == args.command)) is None:
        args = build_parser(load={args.command}).parse_args(argv)
    name = _command_name(args)
    try:
        return int(args.func(args) or 0)
    except InsightError as e:
        print(f"{name}: error: {e}", file=sys.stderr)
    except ModuleNotFoundError as e:  # a handler's lazy import of an extra that is not installed
        if (e.name or "").startswith("insight_"):
            raise  # our own module is missing: a broken install or a bug, not a missing extra
        extra = _extra_of(e.name, args.command)
        print(f"{name}: needs the '{extra}' extra ({e.name} is not installed): {install_hint(extra)}",
              file=sys.stderr)
    except ImportError as e:  # a module that says itself what to install
        print(f"{name}: error: {e}", file=sys.stderr)
    except OSError as e:  # a file or a port the command could not use
        print(f"{name}: error: {e}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
