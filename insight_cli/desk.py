"""`insight desk serve`: run the help desk (docs/desk.md): the robots' help requests, the operators'
page and answers, on SQLite (default) or PostgreSQL (`--db postgresql://...`, several replicas)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    from insight_desk.validate import DEFAULT_MAX_FRAME_BYTES

    p = sub.add_parser("desk", help="the help desk: operators answer robots' help requests")
    desk = p.add_subparsers(dest="desk_command", required=True, metavar="COMMAND")
    s = desk.add_parser("serve", help="serve the desk (HTTP: robot API, operator page, /metrics)")
    s.add_argument("--db", default="sqlite:///insight-desk.sqlite3",
                   help="sqlite:///PATH (default sqlite:///insight-desk.sqlite3) or postgresql://USER@HOST:PORT/DB")
    s.add_argument("--host", default="127.0.0.1", help="listen address (default loopback only)")
    s.add_argument("--port", type=int, default=8470, help="listen port (default 8470; 0: a free one)")
    s.add_argument("--robot-token-file", help="robot tokens, one per line (several while rotating)")
    s.add_argument("--operator-token-file", help="operators, one 'name:token' per line")
    s.add_argument("--session-key-file",
                   help="secret (>= 32 bytes) signing login sessions; share it between replicas "
                        "(default: random per process)")
    s.add_argument("--tls-cert", help="PEM certificate chain: serve https")
    s.add_argument("--tls-key", help="PEM private key of --tls-cert")
    s.add_argument("--allow-insecure", action="store_true",
                   help="serve a non-loopback --host without TLS and both token files")
    s.add_argument("--max-frame-bytes", type=int, default=DEFAULT_MAX_FRAME_BYTES,
                   help=f"largest camera frame (JPEG) a request may carry "
                        f"(default {DEFAULT_MAX_FRAME_BYTES})")
    s.add_argument("--max-body-bytes", type=int, default=1 << 20,
                   help="largest request body (default 1048576)")
    s.add_argument("--max-waiters", type=int, default=1024,
                   help="concurrent long polls for answers per desk process (default 1024)")
    s.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    s.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    import logging

    from insight_desk import auth
    from insight_desk.app import DeskConfig, run

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    config = DeskConfig(
        db=args.db, host=args.host, port=args.port,
        robot_tokens=auth.robot_tokens(args.robot_token_file),
        operators=auth.read_operators(args.operator_token_file),
        session_key=auth.read_session_key(args.session_key_file) if args.session_key_file else None,
        tls_cert=args.tls_cert, tls_key=args.tls_key, allow_insecure=args.allow_insecure,
        max_frame_bytes=args.max_frame_bytes, max_body_bytes=args.max_body_bytes,
        max_waiters=args.max_waiters)
    return run(config)
