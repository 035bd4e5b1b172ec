"""`insight fleet`: the fleet simulator (load generator) against a running sidecar."""

from __future__ import annotations

import argparse
import json
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fleet", help="replay rollout episodes as N robots against a sidecar (open loop)")
    p.add_argument(
        "--address",
        required=True,
        help="gRPC host:port, or a Zenoh endpoint (tcp/127.0.0.1:7447) for --transport zenoh",
    )
    p.add_argument("--data", required=True, help="rollout dataset to replay")
    p.add_argument("--robots", type=int, default=10, help="concurrent robots")
    p.add_argument("--rate", type=float, default=10.0, help="steps per second per robot")
    p.add_argument("--duration", type=float, default=60.0, help="seconds")
    p.add_argument("--transport", choices=["grpc", "stream", "zenoh"], default="grpc")
    p.add_argument("--timeout", type=float, default=1.0, help="deadline of each call, seconds")
    p.add_argument(
        "--control-address",
        default=None,
        help="gRPC host:port for StartEpisode/EndEpisode under --transport zenoh",
    )
    p.add_argument("--allow-remote", action="store_true", help="accept non-loopback addresses")
    p.add_argument("--out", default=None, help="also write the JSON report to this file")
    p.add_argument(
        "--slo",
        action="append",
        default=[],
        metavar="METRIC<OP>NUMBER",
        help="a service-level objective, repeatable: exit 1 when the run misses one "
        "(e.g. 'errors==0' 'p99_ms<=50' 'answered>=0.99'; OP one of <= >= == < >, quoted in a shell; "
        "METRIC one of errors, error_rate, answered, late, steps_per_s, p50_ms, p90_ms, p99_ms, "
        "p999_ms, max_ms, mean_ms)",
    )
    p.set_defaults(func=_fleet)


def _fleet(args: argparse.Namespace) -> int:
    from insight_fleet.loadgen import FleetConfig, run_fleet

    report = run_fleet(
        FleetConfig(
            address=args.address,
            data=args.data,
            robots=args.robots,
            rate_hz=args.rate,
            duration_s=args.duration,
            transport=args.transport,
            timeout_s=args.timeout,
            control_address=args.control_address,
            allow_remote=args.allow_remote,
            slo=tuple(args.slo),
        )
    )
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    # The verdicts on stderr, one line each (stdout stays the JSON report): what a CI log shows.
    for o in report["slo"]["objectives"]:
        verdict = "pass" if o["pass"] else "MISSED"
        print(f"insight fleet: slo {verdict}: {o['objective']} (measured {o['value']})", file=sys.stderr)
    return 0 if report["slo"]["pass"] else 1
