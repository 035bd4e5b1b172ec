"""`insight client score --address ADDR --features FILE.npz [--transport grpc|stream|zenoh]`:
a smoke-test client (like grpcurl for this service), one JSON object per step on stdout; and
`insight client info|reload --address ADDR` (GetModelInfo, AdminService.ReloadModel).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import uuid
from typing import Any

from insight_core.errors import InsightError


def seconds(text: str) -> float:
    """An argparse type: a positive finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive finite number of seconds, got {text!r}")
    return value


def check_address(address: str, transport: str) -> str:
    """`host:port` (port 1..65535) for gRPC, `<protocol>/<address>` for Zenoh."""
    if transport == "zenoh":
        if not re.fullmatch(r"[a-z][a-z0-9-]*/\S+", address):
            raise InsightError("--address", "a Zenoh endpoint such as tcp/127.0.0.1:7447 (--transport "
                               "zenoh)", repr(address))
        return address
    _, sep, port = address.rpartition(":")
    if not sep or (port.isdigit() and not 1 <= int(port) <= 65535):
        raise InsightError("--address", "host:port with a port in 1..65535", repr(address))
    return address


# What a gRPC channel reports when nothing answered at the address (nothing listening, a host that
# does not resolve), as opposed to a status a sidecar sent (its UNAVAILABLE while draining, say).
_NOTHING_ANSWERED = re.compile(r"failed to connect to all addresses|errors resolving|DNS resolution failed")


def no_sidecar(address: str, error: str) -> InsightError:
    """The one line for a sidecar that did not answer at `address` at all: a hint to start one."""
    return InsightError("--address", f"a running sidecar at {address} (is `insight serve` running there?)",
                        " ".join(error.split()))


def check_answered(e: Any, address: str) -> None:
    """Raise `no_sidecar` when no sidecar sent the gRPC error `e`: nothing answered at `address`."""
    import grpc

    if e.code() == grpc.StatusCode.UNAVAILABLE and _NOTHING_ANSWERED.search(e.details() or ""):
        raise no_sidecar(address, f"{e.code().name}: {e.details()}")


def add_security(p: argparse.ArgumentParser) -> None:
    """The gRPC credentials of a sidecar started with --tls-* / --auth-token-file / --admin-token-file."""
    g = p.add_argument_group("gRPC security (a sidecar with TLS or tokens)")
    g.add_argument("--tls", action="store_true", help="TLS with the system's trusted CAs")
    g.add_argument("--root-cert", help="PEM of the CA that signed the sidecar's certificate (implies --tls)")
    g.add_argument("--client-cert", help="PEM client certificate, for mutual TLS")
    g.add_argument("--client-key", help="PEM key of --client-cert")
    g.add_argument("--token-file", help="file holding the bearer token (the admin token for reload)")


def security_kwargs(args: argparse.Namespace) -> dict:
    """HelpClient keyword arguments from `add_security`'s flags (the token read from its file)."""
    from insight_client.net import read_token

    return {"tls": args.tls, "root_cert": args.root_cert, "client_cert": args.client_cert,
            "client_key": args.client_key, "token": read_token(args.token_file, "--token-file")}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("client", help="talk to a running sidecar")
    csub = p.add_subparsers(dest="client_command", required=True, metavar="CLIENT_COMMAND")
    s = csub.add_parser("score", help="score the steps of a features .npz on a running sidecar")
    s.add_argument("--address", default="127.0.0.1:50051",
                   help="host:port for grpc/stream, a Zenoh endpoint (tcp/127.0.0.1:7447) for zenoh")
    s.add_argument("--features", required=True,
                   help=".npz with one [T, 4] float array per step (trimmed features), in file order")
    s.add_argument("--transport", choices=["grpc", "stream", "zenoh"], default="grpc")
    s.add_argument("--robot-id", default="cli")
    s.add_argument("--episode-id", default=None, help="default: a fresh random id")
    s.add_argument("--end", choices=["success", "failure", "unknown"], default=None,
                   help="end the episode with this outcome afterwards (gRPC only) and print its summary")
    s.add_argument("--timeout", type=seconds, default=2.0, help="per-call deadline, seconds")
    add_security(s)
    s.set_defaults(func=_score)
    for name, text in (("info", "print the serving model's version, kind, contract and threshold"),
                       ("reload", "reload the sidecar's checkpoint (as SIGHUP does); a bad file keeps "
                                  "the old model")):
        c = csub.add_parser(name, help=text)
        c.add_argument("--address", default="127.0.0.1:50051", help="gRPC host:port")
        c.add_argument("--timeout", type=seconds, default=30.0, help="deadline, seconds")
        add_security(c)
        c.set_defaults(func=_admin, client_command=name)


def reply_json(step: int, key: str, r: object) -> str:
    from insight_client.proto.insight.v1 import help_pb2 as pb

    ep = r.episode
    return json.dumps({
        "step": step, "key": key, "logit": r.logit, "probability": r.probability, "help": r.help,
        "reason": pb.Reason.Name(r.reason).removeprefix("REASON_").lower(),
        "threshold": r.threshold, "model_version": r.model_version, "approximate": r.approximate,
        "episode_flags": ep.flags,
        "first_help_step": ep.first_help_step if ep.HasField("first_help_step") else None,
        "server_seconds": r.server_seconds,
    })


def _score(args: argparse.Namespace) -> int:
    import grpc

    from insight_cli.npz_input import read_feature_steps
    from insight_client.payload import features_request
    from insight_client.zenoh_client import ZenohCallError

    check_address(args.address, args.transport)
    if args.end and args.transport == "zenoh":
        raise InsightError("--end", "the grpc or stream transport (EndEpisode is a gRPC call)", "zenoh")
    given = [f for f in ("tls", "root_cert", "client_cert", "client_key", "token_file") if getattr(args, f)]
    if given and args.transport == "zenoh":
        raise InsightError("--" + given[0].replace("_", "-"), "the grpc or stream transport (Zenoh's TLS "
                           "is set in its own configuration: docs/security.md)", "zenoh")
    steps = read_feature_steps(args.features)
    episode = args.episode_id or uuid.uuid4().hex[:12]
    reqs = []
    for i, (key, a) in enumerate(steps):
        try:
            reqs.append(features_request(a, args.robot_id, episode, i))
        except ValueError as e:
            raise InsightError(f"--features[{key!r}]", "a [T, 4] features array", str(e)) from None
    summary = None
    try:
        if args.transport == "zenoh":
            from insight_client.zenoh_client import ZenohHelpClient

            with ZenohHelpClient(args.address, deadline_s=args.timeout) as zc:
                try:
                    zc.wait_ready(args.timeout)
                except ZenohCallError as e:
                    raise no_sidecar(args.address, str(e)) from None
                replies = [zc.score(r) for r in reqs]
        else:
            from insight_client.grpc_client import HelpClient

            with HelpClient(args.address, deadline_s=args.timeout, **security_kwargs(args)) as gc:
                if args.transport == "stream":
                    replies = list(gc.stream(reqs, timeout_s=args.timeout * max(1, len(reqs))))
                else:
                    replies = [gc.score(r) for r in reqs]
                if args.end:
                    summary = gc.end_episode(args.robot_id, episode, args.end)
    except grpc.RpcError as e:
        check_answered(e, args.address)
        print(f"insight client score: {e.code().name}: {e.details()}", file=sys.stderr)
        return 1
    except ZenohCallError as e:
        print(f"insight client score: {e}", file=sys.stderr)
        return 1
    for i, (key, _) in enumerate(steps):
        print(reply_json(i, key, replies[i]))
    if summary is not None:
        print(json.dumps({"summary": {"episode_id": episode, "steps": summary.episode.steps,
                                      "flags": summary.episode.flags, "outcome": args.end}}))
    return 0


def _admin(args: argparse.Namespace) -> int:
    import grpc
    from google.protobuf.json_format import MessageToDict

    from insight_client.grpc_client import HelpClient

    check_address(args.address, "grpc")
    try:
        with HelpClient(args.address, deadline_s=args.timeout, **security_kwargs(args)) as gc:
            reply = gc.model_info() if args.client_command == "info" else gc.reload_model()
    except grpc.RpcError as e:
        check_answered(e, args.address)
        print(f"insight client {args.client_command}: {e.code().name}: {e.details()}", file=sys.stderr)
        return 1
    print(json.dumps(MessageToDict(reply, preserving_proto_field_name=True,
                                   always_print_fields_with_no_presence=True)))
    return 0 if args.client_command == "info" or reply.reloaded else 1
