"""`ZenohHelpClient`: the Zenoh client of the sidecar (eclipse-zenoh imported lazily, with a hint).

`decide(request)` is for control loops: one `HelpDecision` within the per-call deadline, from the
sidecar or from the fail-safe policy (`insight_client.decision`), like `HelpClient.decide`.
The plain calls: `score` sends a StepRequest as a query to `insight/<robot_id>/score`; `publish` puts one on
`insight/<robot_id>/steps` and `replies(robot_id)` yields what the sidecar publishes on
`insight/<robot_id>/help`. Answers are ZenohReply messages; an error becomes `ZenohCallError`.
Every call carries the episode's state for the caller (`insight_client.episodes`): `decide`,
`score` and `publish` send the state of the episode's previous reply, and `decide`, `score` and
the `replies` queues keep the state each reply brings.
"""

from __future__ import annotations

import json
import logging
import queue
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from insight_client.decision import (
    DEFAULT_DEADLINE_S,
    DecidingClient,
    HelpDecision,
    StepDecider,
    check_deadline,
    pick_deadline,
)
from insight_client.proto.insight.v1 import help_pb2 as pb

log = logging.getLogger(__name__)


class ZenohCallError(Exception):
    """The sidecar answered with an error (or not at all)."""

    def __init__(self, code: str, message: str, reason: str = ""):
        self.code, self.message, self.reason = code, message, reason
        super().__init__(f"{code}: {message}")


def _zenoh() -> Any:
    try:
        import zenoh
    except ImportError:
        raise ImportError("the Zenoh transport needs eclipse-zenoh: "
                          "pip install 'eclipse-zenoh>=1,<2'") from None
    return zenoh


@dataclass(frozen=True)
class ZenohTls:
    """zenoh's own TLS settings (`transport/link/tls/*`) for `tls/host:port` endpoints."""

    root_ca: str | None = None  # PEM CA the other side's certificate must chain to
    cert: str | None = None  # PEM certificate chain of this side (a listener's, or mTLS)
    key: str | None = None  # PEM private key of `cert`
    mtls: bool = False  # mutual TLS: a listener requires, a connector presents, a certificate
    # Access control (a listener under mTLS): only peers whose certificate's common name is listed
    # may query, put, subscribe or reply on `<prefix>/**`; everything else is denied. () = no ACL.
    allowed_common_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if (self.cert is None) != (self.key is None):
            raise ValueError("zenoh tls: expected cert and key together, got only one of them")
        if self.allowed_common_names and not self.mtls:
            raise ValueError("zenoh tls: allowed_common_names needs mtls=True (names come from client "
                             "certificates), got mtls=False")

    def access_control(self, prefix: str) -> dict[str, Any] | None:
        """zenoh's `access_control` block for `allowed_common_names` (None without names)."""
        if not self.allowed_common_names:
            return None
        messages = ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable"]
        return {"enabled": True, "default_permission": "deny",
                "rules": [{"id": "insight", "messages": messages, "flows": ["ingress", "egress"],
                           "permission": "allow", "key_exprs": [f"{prefix}/**"]}],
                "subjects": [{"id": "fleet", "cert_common_names": list(self.allowed_common_names)}],
                "policies": [{"rules": ["insight"], "subjects": ["fleet"]}]}

    def settings(self) -> dict[str, Any]:
        out: dict[str, Any] = {"enable_mtls": self.mtls}
        if self.root_ca is not None:
            out["root_ca_certificate"] = self.root_ca
        if self.cert is not None:  # one identity whether this side listens or connects
            out.update(listen_certificate=self.cert, listen_private_key=self.key,
                       connect_certificate=self.cert, connect_private_key=self.key)
        return out


def zenoh_config(listen: Sequence[str], connect: Sequence[str] = (), tls: ZenohTls | None = None,
                 prefix: str = "insight") -> Any:
    """A peer-mode zenoh.Config with explicit endpoints and multicast scouting off (and TLS
    settings for tls/ endpoints, and the access control of `tls.allowed_common_names`)."""
    config = _zenoh().Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", "false")
    for key, value in (tls.settings() if tls is not None else {}).items():
        config.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    acl = tls.access_control(prefix) if tls is not None else None
    if acl is not None:
        config.insert_json5("access_control", json.dumps(acl))
    return config


def unwrap(reply: pb.ZenohReply) -> pb.StepReply:
    if reply.WhichOneof("result") == "error":
        raise ZenohCallError(reply.error.code, reply.error.message, reply.error.reason)
    return reply.reply


class ZenohHelpClient(DecidingClient):
    """`ZenohHelpClient("tcp/127.0.0.1:7447")`: a peer connected to the sidecar's endpoint (or
    to several: a list of endpoints, such as replicas or zenohd routers)."""

    def __init__(self, endpoint: str | Sequence[str], deadline_s: float = DEFAULT_DEADLINE_S,
                 fail_safe: str = "ask_for_help", prefix: str = "insight", tls: ZenohTls | None = None,
                 strict: bool = False):
        """`tls` for a `tls/host:port` endpoint: the CA to verify the sidecar by, and for mutual
        TLS this robot's certificate and key (`ZenohTls(ca, cert, key, mtls=True)`); `strict` as
        `HelpClient`'s."""
        self.deadline_s = check_deadline(deadline_s)
        self.decider = StepDecider(fail_safe, strict)
        self.prefix = prefix
        # a peer keeps retrying its connect endpoint: a sidecar that starts later is found
        endpoints = [endpoint] if isinstance(endpoint, str) else list(endpoint)
        self.session = _zenoh().open(zenoh_config([], endpoints, tls))
        self._subscribers: list[Any] = []

    @property
    def timeout_s(self) -> float:
        """The per-call deadline (the earlier name of `deadline_s`)."""
        return self.deadline_s

    def decide(self, request: pb.StepRequest, deadline_s: float | None = None) -> HelpDecision:
        """Score one step within the deadline; the fail-safe decides if the sidecar cannot."""
        start = time.monotonic()
        key = f"{self.prefix}/{request.robot_id}/score"
        self.decider.prepare(request)
        try:
            data = self._get(key, request.SerializeToString(), pick_deadline(self.deadline_s, deadline_s))
            reply = pb.ZenohReply.FromString(data)
        except ZenohCallError as e:
            return self.decider.failed(request, e.code, e.message, time.monotonic() - start)
        except Exception as e:  # a closed or broken session: still one decision per step
            log.warning("zenoh query failed", exc_info=e)
            return self.decider.failed(request, "UNAVAILABLE", f"zenoh: {e}", time.monotonic() - start)
        if reply.WhichOneof("result") == "error":
            return self.decider.failed(request, reply.error.code, reply.error.message,
                                       time.monotonic() - start)
        return self.decider.answered(request, reply.reply, time.monotonic() - start)

    def _get(self, key: str, payload: bytes | None, timeout_s: float | None = None) -> bytes:
        timeout_s = timeout_s or self.deadline_s
        for r in self.session.get(key, payload=payload, timeout=timeout_s):
            if r.ok is not None:
                return r.ok.payload.to_bytes()
            text = r.err.payload.to_bytes().decode(errors="replace")
            # zenoh answers "Timeout" when a matching queryable did not reply in time
            raise ZenohCallError("DEADLINE_EXCEEDED" if text == "Timeout" else "UNKNOWN", text)
        raise ZenohCallError("UNAVAILABLE", f"no answer on {key} within {timeout_s} s")

    def wait_ready(self, timeout_s: float = 5.0) -> None:
        """Wait until the sidecar answers `insight/health` with SERVING."""
        end = time.monotonic() + timeout_s
        while True:
            try:
                if self._get(f"{self.prefix}/health", None) == b"SERVING":
                    return
            except ZenohCallError:
                pass
            if time.monotonic() > end:
                raise ZenohCallError("UNAVAILABLE", f"no SERVING sidecar within {timeout_s} s")
            time.sleep(0.05)

    def score(self, request: pb.StepRequest) -> pb.StepReply:
        self.decider.prepare(request)
        try:
            data = self._get(f"{self.prefix}/{request.robot_id}/score", request.SerializeToString())
            reply = unwrap(pb.ZenohReply.FromString(data))
        except Exception:
            self.decider.unsent(request)
            raise
        self.decider.accepted(request, reply)
        return reply

    def publish(self, request: pb.StepRequest) -> None:
        """Publish a step; its reply arrives on the queue of `replies(robot_id)` (declare it first)."""
        self.decider.prepare(request)
        self.session.put(f"{self.prefix}/{request.robot_id}/steps", request.SerializeToString())

    def replies(self, robot_id: str) -> queue.Queue:
        """A queue receiving the ZenohReply messages published for `robot_id`."""
        q: queue.Queue = queue.Queue(maxsize=1024)

        def on_sample(sample: Any) -> None:
            reply = pb.ZenohReply.FromString(sample.payload.to_bytes())
            if reply.WhichOneof("result") == "reply":
                self.decider.episodes.learn(None, reply.reply)
            q.put_nowait(reply)

        self._subscribers.append(self.session.declare_subscriber(f"{self.prefix}/{robot_id}/help", on_sample))
        return q

    def close(self) -> None:
        for s in self._subscribers:
            s.undeclare()
        self.session.close()

    def __enter__(self) -> ZenohHelpClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
