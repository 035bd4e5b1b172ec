"""Helpers of the desk's tests: a desk served in-process (its own event loop thread, port 0) or as a
real `insight desk serve` process, and a small HTTP client (urllib) with tokens and cookies."""

from __future__ import annotations

import asyncio
import http.cookiejar
import json
import os
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROBOT = "robot-token-" + "r" * 20
OPERATORS = {"operator-token-" + "a" * 20: "ada", "operator-token-" + "b" * 20: "bob"}
ADA, BOB = list(OPERATORS)
JPEG = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4


def new_id() -> str:
    return secrets.token_hex(16)


def body(**over: Any) -> dict[str, Any]:
    b = {"robot_id": "robot-1", "episode_id": "ep-1", "step": 7, "probability": 0.91,
         "reason": "threshold", "task": "pick the cube", "model_version": "m-1",
         "decisions": [[5, 0.2, 0], [6, None, 1], [7, 0.91, 1]]}
    b.update(over)
    return {k: v for k, v in b.items() if v is not ...}


@dataclass
class Reply:
    status: int
    headers: dict[str, str]
    raw: bytes

    @property
    def json(self) -> Any:
        return json.loads(self.raw)

    @property
    def error_field(self) -> str:
        return self.json["error"]["field"]


class Http:
    """urllib with a cookie jar: `call(method, url, token=..., json=..., form=...)` -> Reply."""

    def __init__(self, base: str):
        self.base = base
        self.jar = http.cookiejar.CookieJar()
        self.opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(self.jar),
                                                  _NoRedirect())

    def call(self, method: str, path: str, *, token: str | None = None, json_body: Any = None,
             form: dict[str, str] | None = None, data: bytes | None = None,
             headers: dict[str, str] | None = None,
             timeout_s: float = 60.0) -> Reply:
        h = dict(headers or {})
        if token is not None:
            h["Authorization"] = f"Bearer {token}"
        if json_body is not None:
            data = json.dumps(json_body).encode()
            h.setdefault("Content-Type", "application/json")
        elif form is not None:
            data = urllib.parse.urlencode(form).encode()
            h.setdefault("Content-Type", "application/x-www-form-urlencoded")
        req = urllib.request.Request(self.base + path, data=data, method=method, headers=h)
        try:
            with self.opener.open(req, timeout=timeout_s) as resp:
                return Reply(resp.status, dict(resp.headers), resp.read())
        except urllib.error.HTTPError as e:
            return Reply(e.code, dict(e.headers), e.read())

    def put(self, rid: str, b: Any, token: str | None = ROBOT, **kw: Any) -> Reply:
        return self.call("PUT", f"/api/v1/requests/{rid}", token=token, json_body=b, **kw)

    def answer(self, rid: str, kind: str = "resume", token: str | None = ADA, note: str = "",
               **kw: Any) -> Reply:
        return self.call("POST", f"/api/v1/requests/{rid}/answer", token=token,
                         json_body={"answer": kind, "note": note}, **kw)

    def wait(self, rid: str, wait_s: float = 0, token: str | None = ROBOT, **kw: Any) -> Reply:
        return self.call("GET", f"/api/v1/requests/{rid}/answer?wait_s={wait_s}", token=token, **kw)


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args: Any, **kwargs: Any) -> None:
        return None


class DeskThread:
    """insight_desk.app.start(store, config) on 127.0.0.1 port 0, in its own event loop thread."""

    def __init__(self, store: Any, **config: Any):
        from insight_desk.app import DeskConfig

        config.setdefault("robot_tokens", (ROBOT,))
        config.setdefault("operators", dict(OPERATORS))
        self.config = DeskConfig(db=store.url, port=0, **config)
        self.store = store
        self.url = ""

    def __enter__(self) -> DeskThread:
        from insight_desk.app import start

        self.loop = asyncio.new_event_loop()
        started = threading.Event()
        errors: list[BaseException] = []

        def main() -> None:
            asyncio.set_event_loop(self.loop)
            try:
                self.runner, self.url = self.loop.run_until_complete(start(self.store, self.config))
            except BaseException as e:  # noqa: BLE001 (re-raised in __enter__)
                errors.append(e)
            started.set()
            if not errors:
                self.loop.run_forever()
                self.loop.run_until_complete(self.runner.cleanup())
            self.loop.close()

        self.thread = threading.Thread(target=main, daemon=True)
        self.thread.start()
        started.wait(60)
        if errors:
            raise errors[0]
        self.http = Http(self.url)
        from insight_desk.app import DESK

        self.desk = self.runner.app[DESK]
        return self

    def __exit__(self, *exc: Any) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(60)


@dataclass
class DeskProcess:
    """A real `insight desk serve` process; its URL is read from its start line."""

    db: str
    tmp: Path
    args: list[str] = field(default_factory=list)
    url: str = ""

    def start(self, timeout_s: float = 60.0) -> DeskProcess:
        robot = self.tmp / "robot.token"
        robot.write_text(ROBOT + "\n")
        ops = self.tmp / "operators.tokens"
        ops.write_text("".join(f"{n}:{t}\n" for t, n in OPERATORS.items()))
        self.log = self.tmp / f"desk-{secrets.token_hex(4)}.log"
        cmd = [sys.executable, "-m", "insight_cli.main", "desk", "serve", "--db", self.db, "--port", "0",
               "--robot-token-file", str(robot), "--operator-token-file", str(ops), *self.args]
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = re.search(r"listening on (\S+)", self.log.read_text())
            if m:
                self.url = m.group(1)
                self.http = Http(self.url)
                return self
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        self.kill()
        raise AssertionError(f"insight desk serve did not start:\n{self.log.read_text()}")

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.proc.wait(timeout_s)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(30)


def metric(text: str, name: str) -> float:
    """One unlabelled sample's value in a Prometheus text exposition."""
    m = re.search(rf"^{re.escape(name)} (\S+)$", text, re.M)
    assert m, f"{name} not in the metrics"
    return float(m.group(1))


def until(predicate: Any, timeout_s: float = 30.0, what: str = "condition") -> Any:
    """Poll `predicate` until it returns something truthy (returned), or fail after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {timeout_s} s (last: {value!r})")
        time.sleep(0.05)
