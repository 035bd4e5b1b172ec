"""The Zenoh transport under abuse and behind zenoh's own TLS: bad keys are INVALID_ARGUMENT (not
an IndexError), an oversized payload is refused by size (counted), and on a `tls/` endpoint with
mutual TLS a client without a certificate from the CA gets no answer (its fail-safe decides),
while one with such a certificate is scored. Real zenoh sessions on explicit 127.0.0.1 endpoints,
multicast scouting off; certificates generated at test time."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh
from prometheus_client import CollectorRegistry

from insight_client.payload import features_request
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.zenoh_client import ZenohHelpClient, ZenohTls
from insight_core.scoring import Scorer
from insight_server.config import CoreConfig
from insight_server.model_holder import ModelHolder
from insight_server.prometheus import Metrics
from insight_server.service import ScoringCore
from insight_server.zenoh_bridge import ZenohBridge

from .certs import make_pki
from .conftest import free_port, make_steps, write_checkpoint


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("zpki"))


@pytest.fixture(scope="module")
def core(tmp_path_factory):
    scorer = Scorer.from_checkpoint(write_checkpoint(tmp_path_factory.mktemp("z") / "m", 0))
    registry = CollectorRegistry()
    metrics = Metrics(registry)
    c = ScoringCore(ModelHolder(scorer, None, metrics), metrics, CoreConfig())
    c.registry = registry
    yield c
    c.close()


def _rejected(core, reason: str) -> float:
    return core.registry.get_sample_value("insight_requests_rejected_total", {"reason": reason}) or 0.0


@pytest.fixture(scope="module")
def plain(core):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bridge = ZenohBridge(core, [endpoint], max_message_bytes=1 << 20)
    yield bridge, endpoint
    bridge.stop()


STEP = make_steps(1, seed=4)[0]


# Keys a query may use that reach the bridge's `insight/*/score` queryable.
@pytest.mark.parametrize("key", ["insight/**", "insight/*/score", "insight/**/score", "insight/a b/score",
                                 "insight/r$*/score"])
def test_bad_keys_are_invalid_argument(core, plain, key):
    bridge, endpoint = plain
    before = _rejected(core, "invalid_argument")
    with ZenohHelpClient(endpoint, deadline_s=2.0) as z:
        z.wait_ready()
        data = features_request(STEP, "r1", "e", 0).SerializeToString()
        # no consolidation: on insight/** the health queryable answers under the same key
        answers = z.session.get(key, payload=data, timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE)
        replies = [pb.ZenohReply.FromString(r.ok.payload.to_bytes()) for r in answers
                   if r.ok is not None and r.ok.payload.to_bytes() not in (b"SERVING", b"NOT_SERVING")]
    errors = [r.error for r in replies if r.WhichOneof("result") == "error"]
    assert errors and all(e.code == "INVALID_ARGUMENT" and e.message.startswith("key") for e in errors)
    assert _rejected(core, "invalid_argument") >= before + 1


def test_bad_key_in_process_never_raises(core, plain):
    bridge, _ = plain
    for key in ("", "insight", "**", "insight/", "insight//score", "other/r/score"):
        reply = bridge.handle(key, b"", "zenoh_query", 0.0)
        assert reply.error.code == "INVALID_ARGUMENT" and reply.error.reason == "invalid_argument"


def test_oversized_payload_refused_by_size(core, plain):
    bridge, endpoint = plain
    before = _rejected(core, "too_large")
    big = features_request(np.zeros((100_000, 4), np.float32), "r2", "e", 0)  # 1.6 MB > 1 MiB
    with ZenohHelpClient(endpoint, deadline_s=2.0) as z:
        z.wait_ready()
        raw = z._get("insight/r2/score", big.SerializeToString())
    err = pb.ZenohReply.FromString(raw).error
    assert err.code == "RESOURCE_EXHAUSTED" and "at most 1048576 bytes" in err.message
    assert _rejected(core, "too_large") == before + 1
    # the size alone reaches handle(): the payload was never copied into Python
    assert bridge.handle("insight/r2/score", 5 << 20, "zenoh_query", 0.0).error.reason == "too_large"


def test_undecodable_is_malformed(core, plain):
    bridge, _ = plain
    reply = bridge.handle("insight/r3/score", b"\xff\xff\xff", "zenoh_query", 0.0)
    assert (reply.error.code, reply.error.reason) == ("INVALID_ARGUMENT", "malformed")


@pytest.fixture(scope="module")
def mtls(core, pki):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    tls = ZenohTls(str(pki.ca), str(pki.server_cert), str(pki.server_key), mtls=True)
    bridge = ZenohBridge(core, [endpoint], tls=tls)
    yield endpoint
    bridge.stop()


def test_zenoh_mutual_tls(mtls, pki):
    good = ZenohTls(str(pki.ca), str(pki.client_cert), str(pki.client_key), mtls=True)
    rogue = ZenohTls(str(pki.ca), str(pki.rogue_cert), str(pki.rogue_key), mtls=True)
    no_cert = ZenohTls(str(pki.ca))
    req = features_request(STEP, "robot-1", "e-tls", 0)
    with ZenohHelpClient(mtls, deadline_s=2.0, tls=good) as z:
        z.wait_ready(10.0)
        d = z.decide(req)
        assert d.source == "sidecar" and d.scored
    for tls in (rogue, no_cert):
        with ZenohHelpClient(mtls, deadline_s=0.5, tls=tls) as z:
            d = z.decide(req)  # no session forms: the client's fail-safe decides
            assert d.source == "client" and d.help and d.error.startswith(("UNAVAILABLE", "DEADLINE"))
    plain_tcp = mtls.replace("tls/", "tcp/")
    with ZenohHelpClient(plain_tcp, deadline_s=0.5) as z:
        assert z.decide(req).source == "client"


def test_zenoh_access_control_by_certificate_name(core, pki):
    """mTLS admits any certificate from the CA; the ACL admits only the listed common names."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    tls = ZenohTls(str(pki.ca), str(pki.server_cert), str(pki.server_key), mtls=True,
                   allowed_common_names=("robot-1",))
    bridge = ZenohBridge(core, [endpoint], tls=tls)
    req = features_request(STEP, "robot-1", "e-acl", 0)
    try:
        robot = ZenohTls(str(pki.ca), str(pki.client_cert), str(pki.client_key), mtls=True)
        with ZenohHelpClient(endpoint, deadline_s=2.0, tls=robot) as z:
            z.wait_ready(10.0)
            assert z.decide(req).source == "sidecar"
        # a valid certificate from the same CA, another name (CN insight-sidecar): denied
        other = ZenohTls(str(pki.ca), str(pki.server_cert), str(pki.server_key), mtls=True)
        with ZenohHelpClient(endpoint, deadline_s=0.5, tls=other) as z:
            d = z.decide(features_request(STEP, "robot-1", "e-acl", 1))
            assert d.source == "client" and d.help
    finally:
        bridge.stop()
    with pytest.raises(ValueError, match="needs mtls=True"):
        ZenohTls(str(pki.ca), allowed_common_names=("robot-1",))


def test_zenoh_tls_from_serve_config(pki):
    from insight_core.errors import InsightError
    from insight_server.config import ServeConfig
    from insight_server.security import zenoh_tls

    files = {"tls_cert": str(pki.server_cert), "tls_key": str(pki.server_key)}
    assert zenoh_tls(ServeConfig(**files)) is None  # a tcp/ endpoint: no TLS settings
    tls = zenoh_tls(ServeConfig(zenoh_endpoint="tls/127.0.0.1:7447", tls_client_ca=str(pki.ca),
                                zenoh_allowed_names=("robot-1",), **files))
    assert tls.mtls and tls.root_ca == str(pki.ca) and tls.allowed_common_names == ("robot-1",)
    with pytest.raises(InsightError, match="zenoh_allowed_names"):
        zenoh_tls(ServeConfig(zenoh_endpoint="tls/127.0.0.1:7447", zenoh_allowed_names=("r",), **files))

