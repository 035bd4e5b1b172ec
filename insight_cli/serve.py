"""`insight serve`: run the sidecar (gRPC, Zenoh, /metrics). Flags mirror `ServeConfig` one to one."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing


def add_parser(sub: argparse._SubParsersAction) -> None:
    # Only the dataclass module is imported here (no grpc, zenoh or torch).
    from insight_server.config import ServeConfig, env_name

    p = sub.add_parser("serve", help="run the sidecar service (gRPC, Zenoh, Prometheus /metrics)",
                       description="Settings come from defaults < --config TOML < INSIGHT_* "
                                   "environment variables < flags.")
    p.add_argument("--config", help="TOML file with ServeConfig keys (or $INSIGHT_CONFIG)")
    hints = typing.get_type_hints(ServeConfig)
    for f in dataclasses.fields(ServeConfig):
        flag = "--" + f.name.replace("_", "-")
        text = f"{f.metadata['help']} [{env_name(f.name)}; default {f.default!r}]"
        if hints[f.name] is bool:
            p.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None,
                           help=text)
        else:
            p.add_argument(flag, dest=f.name, default=None, metavar=f.name.upper(), help=text)
    p.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    from insight_core.default_model import default_model_path
    from insight_server.config import ServeConfig, load_config, parse_text

    flags = {}
    for f in dataclasses.fields(ServeConfig):
        value = getattr(args, f.name)
        flags[f.name] = value if value is None or isinstance(value, bool) else parse_text(
            f.name, value, "--" + f.name.replace("_", "-"))
    config = load_config(args.config, flags=flags)
    model = config.model or default_model_path()
    if model is None:
        print("insight serve: no model: this install ships no default model; pass --model CKPT",
              file=sys.stderr)
        return 2
    from insight_server.app import run
    from insight_server.logs import setup_logging

    setup_logging(config.log_level, config.log_format)
    return run(config, model)
