"""Which worker owns a robot, and the hop to it.

With several worker processes, the kernel gives each connection to any worker; a robot's calls
may come over several connections (a policy server scores the steps, the robot ends the
episode). So each robot has one owner, `crc32(robot_id) % N`, that keeps its sessions: a worker
that receives a call for another worker's robot forwards the request bytes, unchanged and with
their metadata (an auth token, say), to the owner over its private Unix socket, and relays the
answer or the status. The owner scores it exactly as if it had come directly.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import grpc.aio

FORWARDED = "x-insight-forwarded-transport"  # metadata: the transport the step first came in on
_DROP = ("user-agent", "content-type", "te", "grpc-")


class Router:
    """Worker `index` of `len(addresses)`; `addresses[i]` is worker i's private listener."""

    def __init__(self, index: int, addresses: Sequence[str]):
        self.index = index
        self.addresses = tuple(addresses)
        self._channels: dict[int, grpc.aio.Channel] = {}

    def owner(self, robot_id: str) -> int:
        return zlib.crc32(robot_id.encode()) % len(self.addresses)

    def channel(self, robot_id: str) -> grpc.aio.Channel | None:
        """The channel to the robot's owner; None when this worker owns it. Call on the loop."""
        i = self.owner(robot_id)
        if i == self.index:
            return None
        if i not in self._channels:
            self._channels[i] = grpc.aio.insecure_channel(self.addresses[i])
        return self._channels[i]

    @staticmethod
    def metadata(context, transport: str) -> tuple[tuple[str, str], ...]:
        """The caller's metadata to pass on, plus the transport it used."""
        kept = tuple((k, v) for k, v in (context.invocation_metadata() or ())
                     if not k.startswith(":") and not k.startswith(_DROP) and k != FORWARDED)
        return (*kept, (FORWARDED, transport))

    async def close(self) -> None:
        for ch in self._channels.values():
            await ch.close()
