"""`insight openpi-serve --policy MODULE:FACTORY [--sidecar ADDR]`: serve an openpi policy over
openpi's websocket protocol, each reply gated by the sidecar's help decision.

`MODULE:FACTORY` names a callable returning an object with `infer(obs) -> dict` (and optionally
`metadata`, `reset()`); `--policy-arg KEY=VALUE` (repeatable) are passed to it as strings. With
`--sidecar none` the policy is served as it is (a plain openpi server). With `--desk-url`, a help
decision raises a request with the help desk (`insight desk`) and the reply carries its id and,
once a person answered, the answer (insight_client.openpi.desk_gate). Once listening, one JSON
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
    p.add_argument("--max-frame-bytes", type=int, default=32 * 1024 * 1024,
                   help="largest observation frame; bigger ones close the connection (1009)")
    p.add_argument("--auth-token-file", help="file with the token clients send (openpi-client api_key)")
    p.add_argument("--tls-cert", help="PEM certificate chain: serve wss://")
    p.add_argument("--tls-key", help="PEM private key of --tls-cert")
    p.add_argument("--tls-client-ca", help="PEM CA client certificates must chain to (mutual TLS)")
    p.add_argument("--allow-insecure", action="store_true",
                   help="serve a non-loopback --host without TLS and a token")
    p.add_argument("--sidecar-token-file", help="file with the sidecar's scoring token")
    p.add_argument("--sidecar-ca", help="PEM CA of the sidecar's TLS certificate (gRPC: implies TLS)")
    p.add_argument("--sidecar-cert", help="PEM client certificate for the sidecar (mutual TLS)")
    p.add_argument("--sidecar-key", help="PEM private key of --sidecar-cert")
    p.add_argument("--desk-url", help="the help desk (http(s)://HOST:PORT): help decisions raise requests")
    p.add_argument("--desk-token-file", help="file with the desk's robot token")
    p.add_argument("--desk-ca", help="PEM CA of the desk's TLS certificate (https)")
    p.add_argument("--desk-retry", type=float, default=0.5,
                   help="seconds between attempts to raise a request while the desk is unreachable")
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
    from insight_client.net import read_token, read_tokens
    from insight_client.openpi.policy import HelpGatedPolicy
    from insight_client.openpi.server import PolicyServer, server_ssl_context

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    if args.desk_url and args.sidecar == "none":
        raise InsightError("--desk-url", "a sidecar (help decisions raise desk requests)", "--sidecar none")
    policy = load_factory(args.policy)(**_kwargs(args.policy_arg))
    client = desk = None
    if args.sidecar != "none":
        if args.transport == "zenoh":
            from insight_client.zenoh_client import ZenohHelpClient, ZenohTls

            tls = (ZenohTls(args.sidecar_ca, args.sidecar_cert, args.sidecar_key,
                            mtls=args.sidecar_cert is not None)
                   if args.sidecar_ca or args.sidecar_cert else None)
            client = ZenohHelpClient(args.sidecar, deadline_s=args.deadline, fail_safe=args.fail_safe,
                                     tls=tls)
        else:
            from insight_client.grpc_client import HelpClient

            client = HelpClient(args.sidecar, deadline_s=args.deadline, fail_safe=args.fail_safe,
                                root_cert=args.sidecar_ca, client_cert=args.sidecar_cert,
                                client_key=args.sidecar_key,
                                token=read_token(args.sidecar_token_file, "--sidecar-token-file"))
        if args.desk_url:
            from insight_client.desk import DeskClient

            desk = DeskClient(args.desk_url, token=read_token(args.desk_token_file, "--desk-token-file"),
                              ca_file=args.desk_ca, retry_s=args.desk_retry)
        policy = HelpGatedPolicy(policy, client, robot_id=args.robot_id, desk=desk)

    def listening(port: int) -> None:
        print(json.dumps({"listening": True, "host": args.host, "port": port}), flush=True)

    try:
        ssl = server_ssl_context(args.tls_cert, args.tls_key, args.tls_client_ca) if args.tls_cert else None
        PolicyServer(policy, args.host, args.port, max_frame_bytes=args.max_frame_bytes,
                     token=read_tokens(args.auth_token_file, "--auth-token-file"), ssl=ssl,
                     allow_insecure=args.allow_insecure).run(listening)
    finally:
        if client is not None:
            client.close()
        if desk is not None:
            desk.close()
    return 0
