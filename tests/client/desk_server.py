"""A real help desk (`insight_desk.app` over a SQLite file) served from a background thread, for
the SDK and flywheel tests: start it on a chosen port (a desk that comes up after the robot
raised), stop it, start it again on the same database, with any DeskConfig bound (max_waiters,
max_open_per_robot, ...); and an operator that answers through the desk's HTTP API with its token."""

from __future__ import annotations

import asyncio
import json
import threading
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

ROBOT_TOKEN = "robot-token-0123456789abcdef"
OPERATOR_TOKEN = "operator-token-0123456789abcdef"
OPERATOR = "ana"


class DeskThread:
    """`insight_desk.app.start` on 127.0.0.1:`port` in its own event loop thread."""

    def __init__(self, db: Path, port: int = 0, *, robot_tokens: tuple[str, ...] = (ROBOT_TOKEN,),
                 operators: dict[str, str] | None = None, tls: tuple[Path, Path] | None = None,
                 **config: Any):
        self.db, self.port, self.tls = f"sqlite:///{db}", port, tls
        self.config = config  # more DeskConfig fields (max_waiters=1, max_open_per_robot=1, ...)
        self.robot_tokens = robot_tokens
        self.operators = {OPERATOR_TOKEN: OPERATOR} if operators is None else operators
        self.url = ""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    def start(self, timeout_s: float = 30.0) -> DeskThread:
        from insight_desk.app import DeskConfig, start
        from insight_desk.store import Store

        started, errors = threading.Event(), []
        loop = asyncio.new_event_loop()
        self._loop = loop

        def main() -> None:
            asyncio.set_event_loop(loop)
            try:
                store_bounds = ("max_frame_bytes", "max_open_per_robot")  # the Store enforces these
                self._store = Store(self.db, **{k: v for k, v in self.config.items() if k in store_bounds})
                config = DeskConfig(db=self.db, port=self.port, robot_tokens=self.robot_tokens,
                                    operators=self.operators,
                                    tls_cert=str(self.tls[0]) if self.tls else None,
                                    tls_key=str(self.tls[1]) if self.tls else None, **self.config)
                self._runner, self.url = loop.run_until_complete(start(self._store, config))
                self.port = int(self.url.rsplit(":", 1)[1])
            except BaseException as e:  # reported by start()
                errors.append(e)
                started.set()
                return
            started.set()
            loop.run_forever()
            loop.run_until_complete(self._runner.cleanup())
            self._store.close()
            loop.close()

        self._thread = threading.Thread(target=main, daemon=True, name="desk")
        self._thread.start()
        if not started.wait(timeout_s) or errors:
            raise RuntimeError(f"the desk did not start: {errors}")
        return self

    def stop(self, timeout_s: float = 30.0) -> None:
        if self._loop is not None and self._thread is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout_s)
            self._loop = self._thread = None

    def __enter__(self) -> DeskThread:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def call(url: str, method: str = "GET", body: Any = None, token: str = OPERATOR_TOKEN) -> tuple[int, Any]:
    """One HTTP call to the desk: (status, parsed JSON)."""
    data = None if body is None else json.dumps(body).encode()
    headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
    req = urllib.request.Request(url, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            return resp.status, json.loads(resp.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def open_requests(desk_url: str) -> list[dict]:
    status, body = call(f"{desk_url}/api/v1/requests?state=open")
    assert status == 200, body
    return body["requests"]


def answer(desk_url: str, request_id: str, kind: str, note: str = "") -> dict:
    """The operator answers (Bearer operator token: no CSRF)."""
    status, body = call(f"{desk_url}/api/v1/requests/{request_id}/answer", "POST",
                        {"answer": kind, "note": note})
    assert status == 200, body
    return body
