"""Which worker owns a robot, and the hop to it.

With several worker processes, the kernel gives each connection to any worker; a robot's calls
may come over several connections (a policy server scores the steps, the robot ends the
episode). So each robot has one owner that keeps its sessions: a worker that receives a call for
another worker's robot forwards the request bytes, unchanged and with their metadata (an auth
token, say), to the owner over its private Unix socket, and relays the answer or the status. The
owner scores it exactly as if it had come directly.

The owner is the first worker to see the robot: robot ids hash into `BUCKETS` buckets, and a
worker that receives a call for a robot of an unclaimed bucket claims that bucket for good. A
robot that keeps one connection (the usual control loop) is therefore always served where its
connection landed, without a hop; only its calls over another connection that the kernel gave
to another worker are relayed. The claims live in a file of one byte per bucket (the worker's
index + 1, 0 when unclaimed) that every worker maps: a read is one byte, a claim takes the file's
lock, and a claim never changes once made, so two workers can never both own a robot.

Zenoh runs in worker 0 and takes part in the same claims: a Zenoh step of a robot that another
worker owns (its episode was started over gRPC there) is relayed to that owner too, with the
sidecar's internal token (made by the parent, accepted by every worker besides the operator's).
"""

from __future__ import annotations

import fcntl
import mmap
import os
import threading
import zlib
from collections.abc import Sequence
from pathlib import Path

import grpc
import grpc.aio

from insight_server.config import MAX_WORKERS

FORWARDED = "x-insight-forwarded-transport"  # metadata: the transport the step first came in on
BUCKETS = 4096  # robot-id buckets; two robots of one bucket share an owner
RELAY_MARGIN_S = 1.0  # a relayed call may take the owner's request timeout plus this
_DROP = ("user-agent", "content-type", "te", "grpc-")


def create_claims(path: str | Path) -> None:
    """The empty claims file (every bucket unclaimed), made by the parent before its workers start."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, bytes(BUCKETS))
    finally:
        os.close(fd)


class Claims:
    """The shared bucket -> owner table (see the module docstring)."""

    def __init__(self, path: str | Path):
        self._fd = os.open(path, os.O_RDWR)
        self._map = mmap.mmap(self._fd, BUCKETS)

    @staticmethod
    def bucket(robot_id: str) -> int:
        return zlib.crc32(robot_id.encode()) % BUCKETS

    def owner(self, robot_id: str, claimant: int) -> int:
        """The robot's owner; `claimant` becomes it when nobody is yet."""
        b = self.bucket(robot_id)
        if held := self._map[b]:
            return held - 1
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            if not self._map[b]:
                self._map[b] = claimant + 1
            return self._map[b] - 1
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)


class Router:
    """Worker `index` of `len(addresses)`; `addresses[i]` is worker i's private listener; `claims`
    is the file made by `create_claims`. Its channels and the mapped file live as long as the
    worker process (nothing closes them earlier)."""

    def __init__(self, index: int, addresses: Sequence[str], claims: str | Path, token: str):
        if not 0 <= index < len(addresses) <= MAX_WORKERS:
            raise ValueError(f"worker index {index} of {len(addresses)} (at most {MAX_WORKERS})")
        self.index = index
        self.addresses = tuple(addresses)
        self.token = token  # the sidecar's internal scoring token: Zenoh's relays carry it
        self._claims = Claims(claims)
        self._channels: dict[int, grpc.aio.Channel] = {}
        self._blocking: dict[int, grpc.Channel] = {}
        self._lock = threading.Lock()

    def elsewhere(self, robot_id: str) -> int | None:
        """The other worker owning the robot; None when this one does (claiming it if nobody did)."""
        i = self._claims.owner(robot_id, self.index)
        return None if i == self.index else i

    def channel(self, robot_id: str) -> grpc.aio.Channel | None:
        """The channel to the robot's owner; None when this worker owns it. Call on the loop."""
        i = self.elsewhere(robot_id)
        if i is None:
            return None
        if i not in self._channels:
            self._channels[i] = grpc.aio.insecure_channel(self.addresses[i])
        return self._channels[i]

    def call(self, owner: int, method: str, data: bytes, transport: str, timeout_s: float) -> bytes:
        """Relay request bytes to worker `owner` from a thread (Zenoh's; gRPC relays use
        `channel`), authorised by the internal token: a Zenoh step carries no bearer token (its
        session's TLS guards it). Raises grpc.RpcError with the owner's status."""
        with self._lock:
            if owner not in self._blocking:
                self._blocking[owner] = grpc.insecure_channel(self.addresses[owner])
            ch = self._blocking[owner]
        return ch.unary_unary(method)(data, timeout=timeout_s, metadata=(
            (FORWARDED, transport), ("authorization", f"Bearer {self.token}")))

    @staticmethod
    def metadata(context, transport: str) -> tuple[tuple[str, str], ...]:
        """The caller's metadata to pass on, plus the transport it used."""
        kept = tuple((k, v) for k, v in (context.invocation_metadata() or ())
                     if not k.startswith(":") and not k.startswith(_DROP) and k != FORWARDED)
        return (*kept, (FORWARDED, transport))
