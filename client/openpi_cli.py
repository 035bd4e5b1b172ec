"""`insight openpi-serve --policy MODULE:FACTORY [--sidecar ADDR]`: serve an openpi policy over
openpi's websocket protocol, each reply gated by the sidecar's help decision.

`MODULE:FACTORY` names a callable returning an object with `infer(obs) -> dict` (and optionally
`metadata`, `reset()`); `--policy-arg KEY=VALUE` (repeatable) are passed to it as strings. With
`--sidecar none` the policy is served as it is (a plain openpi server). Once listening, one JSON
line `{"listening": true, "host": ..., "port": ...}` is printed on stdout.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging

from insight_core.errors import InsightError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("openpi-serve", help="serve an openpi policy over websockets, gated by the sidecar")
    p.add_argument("--policy", required=True, help="MODULE:FACTORY returning the policy object")
    p.add_argument("--policy-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="keyword argument for the factory (repeatable; values are strings)")
    p.add_argument("--host", default="127.0.0.1", help="listen address (default loopback only)")
    p.add_argument("--port", type=int, default=8000, help="listen port (0: a free one)")
    p.add_argument("--sidecar", default="127.0.0.1:50051",
                   help="the sidecar's gRPC host:port, a Zenoh endpoint with --transport zenoh, or 'none'")
    p.add_argument("--transport", choices=["grpc", "zenoh"], default="grpc")
    p.add_argument("--robot-id", default="robot", help="robot id when the observation names none")
    p.add_argument("--deadline", type=float, default=0.05, help="per-step sidecar deadline, seconds")
    p.add_argument("--fail-safe", choices=["ask_for_help", "proceed"], default="ask_for_help",
                   help="the decision when the sidecar cannot answer in time")
    p.set_defaults(func=_serve)


def load_factory(spec: str) -> object:
    module, _, name = spec.partition(":")
    if not module or not name:
        raise InsightError("--policy", "MODULE:FACTORY", spec)
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise InsightError("--policy", "an importable MODULE:FACTORY", f"{spec} ({e})") from None


def _kwargs(pairs: list[str]) -> dict[str, str]:
    bad = [p for p in pairs if "=" not in p]
    if bad:
        raise InsightError("--policy-arg", "KEY=VALUE", bad[0])
    return dict(p.split("=", 1) for p in pairs)


def _serve(args: argparse.Namespace) -> int:
    from insight_client.openpi_policy import HelpGatedPolicy
    from insight_client.openpi_server import PolicyServer

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    policy = load_factory(args.policy)(**_kwargs(args.policy_arg))
    client = None
    if args.sidecar != "none":
        if args.transport == "zenoh":
            from insight_client.zenoh_client import ZenohHelpClient

            client = ZenohHelpClient(args.sidecar, deadline_s=args.deadline, fail_safe=args.fail_safe)
        else:
            from insight_client.grpc_client import HelpClient

            client = HelpClient(args.sidecar, deadline_s=args.deadline, fail_safe=args.fail_safe)
        policy = HelpGatedPolicy(policy, client, robot_id=args.robot_id)

    def listening(port: int) -> None:
        print(json.dumps({"listening": True, "host": args.host, "port": port}), flush=True)

    try:
        PolicyServer(policy, args.host, args.port).run(listening)
    finally:
        if client is not None:
            client.close()
    return 0
