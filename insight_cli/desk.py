"""`insight desk serve`: run the help desk (docs/desk.md): the robots' help requests, the operators'
page and answers, on SQLite (default) or PostgreSQL (`--db postgresql://...`, several replicas).
`insight desk prune`: delete answered requests (with their frames) older than a number of days,
never an open one (retention)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    from insight_desk.store import DEFAULT_MAX_OPEN_PER_ROBOT, DEFAULT_STATEMENT_TIMEOUT_S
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
    s.add_argument("--max-open-per-robot", type=int, default=DEFAULT_MAX_OPEN_PER_ROBOT,
                   help="open requests one robot_id may hold; one more is 429 "
                        f"(default {DEFAULT_MAX_OPEN_PER_ROBOT})")
    s.add_argument("--statement-timeout-s", type=float, default=DEFAULT_STATEMENT_TIMEOUT_S,
                   help="PostgreSQL: a statement running longer fails, answered 503 "
                        f"(default {DEFAULT_STATEMENT_TIMEOUT_S:g})")
    s.add_argument("--cookie-secure", action="store_true",
                   help="mark session cookies Secure although the desk serves http "
                        "(behind a TLS-terminating proxy)")
    s.add_argument("--allowed-host", action="append", default=[], metavar="NAME",
                   help="a Host name the page may be reached by when no --operator-token-file is given "
                        "(besides loopback names and addresses and --host; repeatable)")
    s.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    s.set_defaults(func=_serve)
    pr = desk.add_parser("prune", help="delete answered requests (and their frames) older than D days")
    pr.add_argument("--db", required=True, help="the desk's database URL, as for serve")
    pr.add_argument("--answered-before-days", type=float, required=True, metavar="D",
                    help="delete requests answered more than D days ago (open ones never)")
    pr.set_defaults(func=_prune)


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
        max_waiters=args.max_waiters, max_open_per_robot=args.max_open_per_robot,
        statement_timeout_s=args.statement_timeout_s, cookie_secure=args.cookie_secure,
        allowed_hosts=tuple(args.allowed_host))
    return run(config)


def _prune(args: argparse.Namespace) -> int:
    import math
    import time

    from insight_core.errors import InsightError
    from insight_desk.store import Store, redact

    days = args.answered_before_days
    if not math.isfinite(days) or not 0 <= days <= 36500:
        raise InsightError("answered_before_days", "days in [0, 36500]", days)
    before = time.time() - days * 86400
    store = Store(args.db, migrate=False)
    try:
        counts = store.prune(before)
    finally:
        store.close()
    stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(before))
    print(f"insight desk prune: {redact(args.db)}: deleted {counts['deleted']} answered requests "
          f"({counts['with_frame']} with frames) answered before {stamp}; kept {counts['answered']} "
          f"answered and {counts['open']} open")
    return 0
