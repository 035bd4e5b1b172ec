"""`HelpStream`: one long-lived StreamSteps call, one `HelpDecision` per step, a deadline per step.

gRPC deadlines bound a whole call, not one message of a stream, so the stream is opened without
one and each step waits at most `deadline_s` for its reply. A step that times out, or a stream
that ends with an error, gets the fail-safe decision; the stream is then cancelled and the next
step opens a fresh one (a reconnect). Replies are matched to their step (robot, episode, index),
so nothing from a cancelled stream can be taken for a later step's answer.
"""

from __future__ import annotations

import queue
import threading
import time

import grpc

from insight_client.decision import HelpDecision, StepDecider, pick_deadline
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc

_END = object()  # the server closed the stream without an error


class _Call:
    """One open StreamSteps call: a request queue feeding it and a thread reading its replies."""

    def __init__(self, stub: pb_grpc.HelpServiceStub):
        self.requests: queue.Queue = queue.Queue()
        self.replies: queue.Queue = queue.Queue()
        self.call = stub.StreamSteps(iter(self.requests.get, None))
        threading.Thread(target=self._read, daemon=True, name="insight-stream").start()

    def _read(self) -> None:
        try:
            for reply in self.call:
                self.replies.put(reply)
            self.replies.put(_END)
        except grpc.RpcError as e:
            self.replies.put(e)

    def close(self) -> None:
        self.requests.put(None)
        self.call.cancel()


class HelpStream:
    """`with client.open_stream() as s: decision = s.decide(request)`; not for concurrent use."""

    def __init__(self, stub: pb_grpc.HelpServiceStub, deadline_s: float, decider: StepDecider):
        self._stub, self.deadline_s, self.decider = stub, deadline_s, decider
        self._call: _Call | None = None
        self.opened = 0  # streams opened so far (1 + reconnects)

    def decide(self, request: pb.StepRequest, deadline_s: float | None = None) -> HelpDecision:
        start = time.monotonic()
        end = start + pick_deadline(self.deadline_s, deadline_s)
        if self._call is None:
            self._call = _Call(self._stub)
            self.opened += 1
        call = self._call
        self.decider.prepare(request)
        call.requests.put(request)
        key = (request.robot_id, request.episode_id, request.step_index)
        while True:
            try:
                item = call.replies.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                self._drop()
                return self.decider.failed(request, "DEADLINE_EXCEEDED",
                                           f"no reply on the stream within {end - start:.3f} s",
                                           time.monotonic() - start)
            if isinstance(item, pb.StepReply):
                if (item.robot_id, item.episode_id, item.step_index) == key:
                    return self.decider.answered(request, item, time.monotonic() - start)
                continue  # a late answer to an earlier step
            self._drop()
            code, message = ((item.code().name, item.details() or "") if isinstance(item, grpc.RpcError)
                             else ("UNAVAILABLE", "the server closed the stream"))
            return self.decider.failed(request, code, message, time.monotonic() - start)

    def _drop(self) -> None:
        if self._call is not None:
            self._call.close()
            self._call = None

    def close(self) -> None:
        self._drop()

    def __enter__(self) -> HelpStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
