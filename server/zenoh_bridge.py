"""The Zenoh transport: the same StepRequest over a queryable and a subscriber.

- queryable `insight/*/score`: each query carries a StepRequest and is answered with a
  ZenohReply (a StepReply, or an Error with the gRPC status name and the message). Declared
  complete, so a query goes to one replica (the nearest) when several serve the mesh;
- subscriber `insight/<robots>/steps` (`robots` a key expression for the robot chunk, `*` by
  default, `--zenoh-robots`): each sample is a StepRequest; its ZenohReply is published on
  `insight/<robot_id>/help`. Every replica's subscriber gets every matching sample, so replicas on
  one mesh split the fleet by disjoint `robots` expressions and each step is scored once.
Any replica can score any step: the episode's state travels in the request (`episode_state`).
Peer mode; listens only on the configured endpoint (loopback by default), multicast scouting
off, optional router endpoints to connect to; `insight/health` answers SERVING / NOT_SERVING.
Work leaves Zenoh's callback threads at once: queries go to a small pool, samples to one ordered
worker, each behind a bounded count of waiting messages (beyond it: RESOURCE_EXHAUSTED, counted).
A key that is not `<prefix>/<robot_id>/score|steps` (e.g. a query on `insight/**`) is
INVALID_ARGUMENT. Size: zenoh itself reassembles a whole message before the callback runs (that
copy, the message's size, is zenoh's and cannot be refused earlier); the bridge checks
`len(payload)` against `max_message_bytes` before copying it into Python.
With `tls` and a `tls/` endpoint, zenoh's own TLS (mutual with `ZenohTls(mtls=True)`) guards the link;
`ZenohTls(allowed_common_names=...)` adds zenoh's access control: only those certificates' peers
may use `<prefix>/**`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from google.protobuf.message import DecodeError

from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.zenoh_client import ZenohTls, zenoh_config
from insight_core.errors import InsightError
from insight_server import wire
from insight_server.errors import Malformed, MessageTooLarge, Overloaded
from insight_server.payload import check_id
from insight_server.service import ScoringCore

log = logging.getLogger(__name__)


class _Lane:
    """An executor with a bounded number of waiting-or-running messages."""

    def __init__(self, workers: int, capacity: int, name: str):
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=name)
        self.slots = threading.BoundedSemaphore(capacity)

    def try_submit(self, fn: Any, *args: Any) -> bool:
        if not self.slots.acquire(blocking=False):
            return False

        def run() -> None:
            try:
                fn(*args)
            finally:
                self.slots.release()

        self.pool.submit(run)
        return True


class ZenohBridge:
    """Serves the scoring core over Zenoh until `stop`."""

    def __init__(self, core: ScoringCore, listen: Sequence[str], connect: Sequence[str] = (),
                 prefix: str = "insight", max_message_bytes: int = 4 * 1024 * 1024,
                 workers: int = 4, capacity: int = 64, tls: ZenohTls | None = None,
                 robots: str = "*"):
        """`robots`: the key expression of the robot chunk whose published steps this serves."""
        import zenoh

        self.core = core
        self.prefix = prefix
        self.max_message_bytes = max_message_bytes
        self._queries = _Lane(workers, capacity, "insight-zenoh-query")
        self._samples = _Lane(1, capacity, "insight-zenoh-steps")
        self.session = zenoh.open(zenoh_config(listen, connect, tls, prefix))
        self._queryable = self.session.declare_queryable(f"{prefix}/*/score", self._on_query, complete=True)
        try:
            steps = zenoh.KeyExpr(f"{prefix}/{robots}/steps")
        except Exception as e:  # zenoh's own validation error
            self.session.close()
            raise InsightError("zenoh_robots", "a key expression for one chunk, such as '*' or "
                               "'site-a-$*'", f"{robots!r} ({e})") from None
        self._subscriber = self.session.declare_subscriber(steps, self._on_sample)
        self._health = self.session.declare_queryable(f"{prefix}/health", self._on_health)
        log.info("Zenoh listening", extra={"listen": list(listen), "connect": list(connect),
                                           "robots": robots})

    def _on_health(self, query: Any) -> None:
        query.reply(query.key_expr, b"NOT_SERVING" if self.core.draining else b"SERVING")

    def _on_query(self, query: Any) -> None:
        t0 = time.perf_counter()
        if not self._queries.try_submit(self._answer_query, query, t0):
            query.reply(query.key_expr, self._refuse().SerializeToString())

    def _on_sample(self, sample: Any) -> None:
        t0 = time.perf_counter()
        key = str(sample.key_expr)
        data = self._bytes(sample.payload)
        if not self._samples.try_submit(self._answer_sample, key, data, t0):
            self._publish(key, self._refuse())

    def _bytes(self, payload: Any) -> bytes | int:
        """The payload's bytes, or its size alone when over the limit (never copied then)."""
        if payload is None:
            return b""
        n = len(payload)
        return n if n > self.max_message_bytes else payload.to_bytes()

    def _answer_query(self, query: Any, t0: float) -> None:
        try:
            reply = self.handle(str(query.key_expr), self._bytes(query.payload), "zenoh_query", t0)
            query.reply(query.key_expr, reply.SerializeToString())
        finally:
            query.drop()

    def _answer_sample(self, key: str, data: bytes | int, t0: float) -> None:
        self._publish(key, self.handle(key, data, "zenoh_pubsub", t0))

    def robot_of(self, key: str) -> str:
        """The robot segment of `<prefix>/<robot_id>/score|steps` (InsightError otherwise)."""
        head, _, rest = key.partition(f"{self.prefix}/")
        robot, _, kind = rest.partition("/")
        if head or kind not in ("score", "steps"):
            raise InsightError("key", f"'{self.prefix}/<robot_id>/score' or '.../steps'", repr(key[:160]))
        return check_id(robot, "key (robot_id segment)")

    def _publish(self, key: str, reply: pb.ZenohReply) -> None:
        try:
            robot = self.robot_of(key)
        except InsightError:  # nowhere to answer: the refusal was counted by `handle`
            return
        self.session.put(f"{self.prefix}/{robot}/help", reply.SerializeToString())

    def _refuse(self) -> pb.ZenohReply:
        return self._error(Overloaded("zenoh: expected a free worker, got all busy (overloaded)"))

    def _error(self, exc: BaseException, req: pb.StepRequest | None = None) -> pb.ZenohReply:
        f = self.core.failure(exc)
        out = pb.ZenohReply(error=wire.error_to_proto(f))
        if req is not None:
            out.robot_id, out.episode_id, out.step_index = req.robot_id, req.episode_id, req.step_index
        return out

    def handle(self, key: str, data: bytes | int, transport: str, t0: float) -> pb.ZenohReply:
        """Decode, score and answer one StepRequest arriving on `key` (`data` an int: the size of
        a payload too large to copy)."""
        req = pb.StepRequest()
        try:
            size = data if isinstance(data, int) else len(data)
            if size > self.max_message_bytes:
                raise MessageTooLarge("message", f"at most {self.max_message_bytes} bytes", size)
            key_robot = self.robot_of(key)
            try:
                req.ParseFromString(data)
            except DecodeError:
                raise Malformed("message", "a serialized insight.v1.StepRequest",
                                f"{len(data)} undecodable bytes") from None
            if req.robot_id != key_robot:
                raise InsightError("robot_id", f"{key_robot!r} (the key's robot segment)",
                                   repr(req.robot_id))
            ids = {"robot_id": req.robot_id, "episode_id": req.episode_id, "step_index": req.step_index}
            result = self.core.score_step(wire.step_from_proto(req), transport, t0)
            return pb.ZenohReply(reply=wire.reply_to_proto(result), **ids)
        except Exception as e:  # every failure is answered as an Error, never a traceback
            return self._error(e, req)

    def stop(self) -> None:
        """Stop taking messages, finish the ones in hand, close the session."""
        self._queryable.undeclare()
        self._health.undeclare()
        self._subscriber.undeclare()
        self._queries.pool.shutdown(wait=True)
        self._samples.pool.shutdown(wait=True)
        self.session.close()
