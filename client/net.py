"""Listener addresses: is one reachable beyond this machine? (shared by the sidecar's exposure
check and the openpi policy server; torch- and grpc-free)."""

from __future__ import annotations

import hmac
import ipaddress
from collections.abc import Sequence
from pathlib import Path

from insight_core.errors import InsightError

# A token shorter than this is a configuration mistake (a guessable secret).
MIN_TOKEN_CHARS = 16


def read_tokens(path: str | None, field: str = "auth_token_file") -> tuple[str, ...] | None:
    """The tokens in `path`, one per non-empty line (several while a token is being rotated);
    None without a path. Raises InsightError (a ValueError) naming `field`."""
    if path is None:
        return None
    try:
        lines = [line.strip() for line in Path(path).read_text().splitlines()]
    except (OSError, UnicodeDecodeError) as e:
        raise InsightError(field, "a readable file holding the token", f"{path}: {e}") from None
    tokens = tuple(t for t in lines if t)
    bad = [t for t in tokens if len(t) < MIN_TOKEN_CHARS or any(c.isspace() for c in t)]
    if not tokens or bad:
        got = f"{len(bad[0])} characters" if bad else "an empty file"
        raise InsightError(field, f"tokens of at least {MIN_TOKEN_CHARS} non-space characters, one per line",
                           f"{got} in {path}")
    return tokens


def read_token(path: str | None, field: str = "auth_token_file") -> str | None:
    """A client's token: the first in `path` (see read_tokens); None without a path."""
    tokens = read_tokens(path, field)
    return None if tokens is None else tokens[0]


def host_of(address: str) -> str:
    """The host of `host:port`, `[v6]:port`, a bare host, or a Zenoh endpoint `proto/host:port[#...]`."""
    address = address.split("#", 1)[0]
    if "/" in address:
        address = address.split("/", 1)[1]
    if address.startswith("["):
        return address[1:].partition("]")[0]
    return address.rpartition(":")[0] if address.count(":") == 1 else address


def is_loopback(address: str) -> bool:
    """True when `address` binds only the loopback interface (0.0.0.0, :: and names other than
    localhost are not)."""
    host = host_of(address)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def bearer(value: str | bytes | None) -> str | None:
    """The token of an `Authorization` value `Bearer <token>` (or openpi-client's `Api-Key <token>`)."""
    if value is None:
        return None
    text = value.decode(errors="replace") if isinstance(value, bytes) else str(value)
    scheme, _, token = text.strip().partition(" ")
    return token.strip() or None if scheme.lower() in ("bearer", "api-key") else None


def token_ok(expected: str | Sequence[str] | None, given: str | None) -> bool:
    """Constant-time comparison against each accepted token; no expected token: anything passes."""
    if expected is None:
        return True
    if given is None:
        return False
    accepted = (expected,) if isinstance(expected, str) else tuple(expected)
    ok = False
    for token in accepted:  # every token compared, whichever matches
        ok |= hmac.compare_digest(token.encode(), given.encode())
    return ok
