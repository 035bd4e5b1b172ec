"""Who may call the desk: robot tokens, operator tokens (`name:token` lines: the name is who
answered), signed login sessions with their CSRF token, and the exposure check that refuses an
unprotected non-loopback listener (the sidecar's rule, docs/desk.md "Exposure").

Sessions are stateless: the cookie holds the operator's name, the session's CSRF token and when
it was issued, signed with HMAC-SHA256 by the desk's session key (`--session-key-file`; a random
key per process without one, so replicas behind one address need the same file). Tokens and
signatures are compared in constant time.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import re
import secrets
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from insight_client.net import MIN_TOKEN_CHARS, is_loopback, read_tokens, token_ok
from insight_core.errors import InsightError

SESSION_COOKIE = "insight_desk_session"
LOGIN_COOKIE = "insight_desk_login"
SESSION_MAX_AGE_S = 12 * 3600
LOGIN_MAX_AGE_S = 3600
OPERATOR_NAME = re.compile(r"[A-Za-z0-9_.@-]{1,128}")
# The operator's name when no --operator-token-file is given (a loopback-only desk, or
# --allow-insecure): every caller is this operator.
LOCAL_OPERATOR = "local"


class Unauthorized(InsightError):
    """No credential, or a wrong one (HTTP 401)."""


class Forbidden(InsightError):
    """A valid credential that may not do this, or a missing CSRF token (HTTP 403)."""


def read_operators(path: str | None) -> dict[str, str] | None:
    """token -> operator name, from `name:token` lines (several lines per name while rotating);
    None without a path."""
    if path is None:
        return None
    field = "operator_token_file"
    try:
        lines = Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InsightError(field, "a readable file of name:token lines", f"{path}: {e}") from None
    out: dict[str, str] = {}
    for number, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, token = line.partition(":")
        name, token = name.strip(), token.strip()
        where = f"line {number} of {path}"
        if not sep or not OPERATOR_NAME.fullmatch(name):
            raise InsightError(field, "name:token lines, the name of letters, digits and _.@- "
                               "(at most 128)", where)
        if len(token) < MIN_TOKEN_CHARS or any(c.isspace() for c in token):
            raise InsightError(field, f"a token of at least {MIN_TOKEN_CHARS} non-space characters",
                               f"{len(token)} characters on {where}")
        if token in out and out[token] != name:
            raise InsightError(field, "one name per token", f"a token shared by {out[token]} and {name}")
        out[token] = name
    if not out:
        raise InsightError(field, "at least one name:token line", f"none in {path}")
    return out


def read_session_key(path: str | None) -> bytes:
    """The session signing key in `path` (at least 32 bytes); a random one without a path."""
    if path is None:
        return secrets.token_bytes(32)
    try:
        key = Path(path).read_bytes().strip()
    except OSError as e:
        raise InsightError("session_key_file", "a readable file", f"{path}: {e}") from None
    if len(key) < 32:
        raise InsightError("session_key_file", "at least 32 bytes of secret", f"{len(key)} bytes in {path}")
    return key


def robot_tokens(path: str | None) -> tuple[str, ...] | None:
    return read_tokens(path, "robot_token_file")


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


@dataclass(frozen=True)
class Session:
    operator: str
    csrf: str
    issued_at: float


class Signer:
    """Signs and checks the session and login cookies."""

    def __init__(self, key: bytes, clock=time.time):
        self.key = key
        self.clock = clock

    def _sign(self, kind: str, payload: dict) -> str:
        body = _b64(json.dumps({**payload, "k": kind}, separators=(",", ":")).encode())
        mac = hmac.new(self.key, body.encode(), hashlib.sha256).digest()
        return f"{body}.{_b64(mac)}"

    def _open(self, kind: str, value: str | None, max_age_s: float) -> dict | None:
        if not value or value.count(".") != 1:
            return None
        body, mac = value.split(".")
        try:
            want = hmac.new(self.key, body.encode(), hashlib.sha256).digest()
            if not hmac.compare_digest(want, _unb64(mac)):
                return None
            payload = json.loads(_unb64(body))
        except (ValueError, TypeError):
            return None
        if not isinstance(payload, dict) or payload.get("k") != kind:
            return None
        issued = payload.get("t")
        if not isinstance(issued, int | float) or not 0 <= self.clock() - issued <= max_age_s:
            return None
        return payload

    def session(self, operator: str) -> tuple[str, Session]:
        s = Session(operator, secrets.token_urlsafe(24), self.clock())
        return self._sign("session", {"o": s.operator, "c": s.csrf, "t": s.issued_at}), s

    def open_session(self, value: str | None) -> Session | None:
        p = self._open("session", value, SESSION_MAX_AGE_S)
        if p is None or not isinstance(p.get("o"), str) or not isinstance(p.get("c"), str):
            return None
        return Session(p["o"], p["c"], p["t"])

    def login_nonce(self) -> tuple[str, str]:
        nonce = secrets.token_urlsafe(24)
        return self._sign("login", {"n": nonce, "t": self.clock()}), nonce

    def login_ok(self, cookie: str | None, nonce: str | None) -> bool:
        p = self._open("login", cookie, LOGIN_MAX_AGE_S)
        return (p is not None and isinstance(nonce, str) and isinstance(p.get("n"), str)
                and hmac.compare_digest(p["n"].encode(), nonce.encode()))


def operator_of_token(operators: dict[str, str], token: str | None) -> str | None:
    """The operator whose token this is (constant-time against every token), or None."""
    if token is None:
        return None
    found = None
    for known, name in operators.items():
        if hmac.compare_digest(known.encode(), token.encode()):
            found = name
    return found


def robot_ok(tokens: Sequence[str] | None, token: str | None) -> bool:
    return token_ok(tokens, token)


def exposure_problem(host: str, *, tls: bool, robot_tokens: bool, operator_tokens: bool,
                     allow_insecure: bool) -> InsightError | None:
    """The sidecar's rule (insight_server.security.exposure_problems) for the desk's one listener:
    a non-loopback host needs TLS and both token files, or --allow-insecure."""
    if is_loopback(host) or allow_insecure:
        return None
    missing = [what for what, ok in (("TLS (--tls-cert, --tls-key)", tls),
                                     ("--robot-token-file", robot_tokens),
                                     ("--operator-token-file", operator_tokens)) if not ok]
    if not missing:
        return None
    return InsightError("host", "TLS and both token files (or a loopback-only address)",
                        f"{host} without {', '.join(missing)} (pass --allow-insecure to accept)")
