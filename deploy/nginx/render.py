"""Render deploy/nginx/grpc-proxy.conf for a listen address and a list of replicas.

    python deploy/nginx/render.py --listen 127.0.0.1:8080 127.0.0.1:50051 127.0.0.1:50052 > nginx.conf

The tests and the scale benchmark render the shipped file with this function, so the file they
run is the one shipped. Standard library only.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Sequence
from pathlib import Path

TEMPLATE = Path(__file__).with_name("grpc-proxy.conf")
_ADDRESS = re.compile(r"^(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.-]+):\d{1,5}$")


def render(listen: str, servers: Sequence[str], template: Path = TEMPLATE,
           max_fails: int = 1, fail_timeout_s: int = 10) -> str:
    """The config text: `listen` (host:port) and one upstream `server` line per replica address."""
    if not servers:
        raise ValueError("servers: expected at least one replica address, got none")
    for address in (listen, *servers):
        if not _ADDRESS.match(address):
            raise ValueError(f"address: expected host:port, got {address!r}")
    lines = "\n".join(f"        server {s} max_fails={max_fails} fail_timeout={fail_timeout_s}s;"
                      for s in servers)
    return template.read_text().replace("@LISTEN@", listen).replace("@SERVERS@", lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--listen", required=True, help="host:port of the proxy's HTTP/2 listener")
    parser.add_argument("servers", nargs="+", help="host:port of each sidecar replica")
    args = parser.parse_args(argv)
    sys.stdout.write(render(args.listen, args.servers))
    return 0


if __name__ == "__main__":
    sys.exit(main())
