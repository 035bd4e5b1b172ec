"""The openpi policy server hardened: a frame size limit, a token on the websocket upgrade, wss://
with (mutual) TLS, the exposure check, and per-connection state (a bad frame on one connection
never affects another). The sidecar behind HelpGatedPolicy is a real in-process scoring core on
a Zenoh bridge (explicit 127.0.0.1 endpoint, scouting off)."""

from __future__ import annotations

import logging
import ssl

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from insight_client.openpi.msgpack import packb, unpackb
from insight_client.openpi.policy import HelpGatedPolicy
from insight_client.openpi.server import PolicyServer, server_ssl_context
from insight_client.zenoh_client import ZenohHelpClient
from insight_core.scoring import Scorer
from insight_server.model_holder import ModelHolder
from insight_server.prometheus import Metrics
from insight_server.service import ScoringCore
from insight_server.zenoh_bridge import ZenohBridge
from tests.client.conftest import free_port
from tests.client.scripted_policy import make
from tests.server.certs import make_pki
from tests.server.conftest import write_checkpoint

pytest.importorskip("msgpack")
websockets_sync = pytest.importorskip("websockets.sync.client")
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus  # noqa: E402

OBS = {"state": np.array([0.1, 0.2, 0.3, 0.4], np.float32), "prompt": "reach"}
TOKEN = "openpi-token-0123456789abcdef"


@pytest.fixture(scope="module")
def decider(tmp_path_factory):
    """A ZenohHelpClient of a real in-process sidecar core."""
    scorer = Scorer.from_checkpoint(write_checkpoint(tmp_path_factory.mktemp("op") / "m", 0))
    metrics = Metrics(CollectorRegistry())
    core = ScoringCore(ModelHolder(scorer, None, metrics), metrics)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bridge = ZenohBridge(core, [endpoint])
    client = ZenohHelpClient(endpoint, deadline_s=5.0)
    client.wait_ready(10.0)
    yield client
    client.close()
    bridge.stop()
    core.close()


def _connect(port: int, **kw):
    return websockets_sync.connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, **kw)


def _served(connect) -> bool:
    """True when a connection opens and a step is answered (a refusal at any stage: False)."""
    try:
        with connect() as ws:
            ws.recv()
            ws.send(packb(OBS))
            return "insight_scored" in unpackb(ws.recv())
    except (OSError, ssl.SSLError, ConnectionClosed, InvalidHandshake, TimeoutError):
        return False


def test_frames_over_the_limit_close_only_that_connection(decider):
    server = PolicyServer(HelpGatedPolicy(make(), decider), "127.0.0.1", 0, max_frame_bytes=64 * 1024)
    with server.running() as port:
        with _connect(port) as ws:
            ws.recv()
            ws.send(packb({**OBS, "pad": np.zeros(100_000, np.uint8)}))  # 100 kB > 64 KiB
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv()
            assert closed.value.rcvd.code == 1009
        with _connect(port) as ws:  # the server is fine
            ws.recv()
            ws.send(packb(OBS))
            assert unpackb(ws.recv())["insight_scored"]
    assert server.rejected["too_large"] == 1


def test_token_on_the_upgrade(decider):
    server = PolicyServer(HelpGatedPolicy(make(), decider), "127.0.0.1", 0, token=TOKEN)
    with server.running() as port:
        for headers in (None, {"Authorization": "Api-Key wrong-token-0123456789"},
                        {"Authorization": f"Basic {TOKEN}"}):
            with pytest.raises(InvalidStatus) as refused:
                _connect(port, additional_headers=headers).close()
            assert refused.value.response.status_code == 401
        for scheme in ("Api-Key", "Bearer"):  # openpi-client's api_key sends Api-Key
            with _connect(port, additional_headers={"Authorization": f"{scheme} {TOKEN}"}) as ws:
                ws.recv()
                ws.send(packb(OBS))
                assert unpackb(ws.recv())["insight_scored"]
    assert server.rejected["unauthenticated"] == 3


def test_wss_with_mutual_tls(decider, tmp_path):
    pki = make_pki(tmp_path / "pki")
    ctx = server_ssl_context(str(pki.server_cert), str(pki.server_key), str(pki.ca))
    server = PolicyServer(HelpGatedPolicy(make(), decider), "127.0.0.1", 0, ssl=ctx, token=TOKEN)

    def client_ctx(cert=None, key=None) -> ssl.SSLContext:
        c = ssl.create_default_context(cafile=str(pki.ca))
        if cert:
            c.load_cert_chain(str(cert), str(key))
        return c

    auth = {"Authorization": f"Api-Key {TOKEN}"}
    with server.running() as port:
        url = f"wss://127.0.0.1:{port}"
        with websockets_sync.connect(url, ssl=client_ctx(pki.client_cert, pki.client_key),
                                     additional_headers=auth, max_size=None) as ws:
            ws.recv()
            ws.send(packb(OBS))
            assert unpackb(ws.recv())["insight_scored"]
        for bad in (client_ctx(), client_ctx(pki.rogue_cert, pki.rogue_key)):
            assert not _served(lambda bad=bad: websockets_sync.connect(url, ssl=bad, additional_headers=auth))
        assert not _served(lambda: _connect(port, additional_headers=auth, open_timeout=2))  # ws:// to wss

def test_exposure_check():
    with pytest.raises(ValueError, match="without TLS and without a token"):
        PolicyServer(object(), "0.0.0.0", 0).check_exposure()
    with pytest.raises(ValueError, match="without TLS"):
        PolicyServer(object(), "0.0.0.0", 0, token=TOKEN).check_exposure()
    PolicyServer(object(), "0.0.0.0", 0, allow_insecure=True).check_exposure()
    PolicyServer(object(), "127.0.0.1", 0).check_exposure()
    with pytest.raises(RuntimeError, match="openpi listener"), PolicyServer(object(), "0.0.0.0", 0).running():
        pass


def test_a_bad_frame_on_one_connection_never_affects_another(decider):
    gated = HelpGatedPolicy(make(), decider, robot_id="shared")
    with PolicyServer(gated, "127.0.0.1", 0).running() as port:
        with _connect(port) as a, _connect(port) as b:
            a.recv(), b.recv()
            b.send(packb({**OBS, "insight_episode_id": "ep-b"}))
            assert unpackb(b.recv())["insight_step_index"] == 0
            a.send(packb({**OBS, "insight_episode_id": "bad/id"}))  # refused by the sidecar: help
            refused = unpackb(a.recv())
            assert refused["insight_help"] and refused["insight_reason"] == "rejected"
            assert "episode_id" in refused["insight_error"]
            a.send(packb(OBS))  # the refused id changed nothing: a's own episode, at step 0
            assert unpackb(a.recv())["insight_step_index"] == 0
            b.send(packb(OBS))  # same connection, no id: continues its own episode
            reply = unpackb(b.recv())
            assert reply["insight_scored"] and reply["insight_episode_id"] == "ep-b"
            assert reply["insight_step_index"] == 1
        with _connect(port) as c:  # a new connection starts clean
            c.recv()
            c.send(packb(OBS))
            reply = unpackb(c.recv())
            assert reply["insight_scored"] and reply["insight_step_index"] == 0


def _tagged(kind: str, **fields) -> dict:
    return {f"__{kind}__".encode(): True, **{k.encode(): v for k, v in fields.items()}}


# Frames that do not decode, each with the field its one-line error must name.
BAD_FRAMES = [
    ({**OBS, "gripper": _tagged("npgeneric", data=300, dtype="|u1")}, "gripper.data"),  # over uint8
    ({**OBS, "step": _tagged("npgeneric", data=2**63, dtype="<i8")}, "step.data"),  # over int64
    ({**OBS, "step": _tagged("npgeneric", data=-1, dtype="<u4")}, "step.data"),
    ({**OBS, "flag": _tagged("npgeneric", data=None, dtype="<f4")}, "flag.data"),
    ({**OBS, "state": _tagged("ndarray", data=b"\0" * 16, dtype="<f4", shape=[-2, -2])}, "state.shape"),
    ({**OBS, "state": _tagged("ndarray", data=b"\0" * 16, dtype="<f4", shape="4")}, "state.shape"),
    ({**OBS, "state": _tagged("ndarray", data=b"\0" * 15, dtype="<f4", shape=[4])}, "state.data"),
    ({**OBS, "state": _tagged("ndarray", data=b"\0" * 16, dtype="f4,(", shape=[4])}, "state.dtype"),
    ({**OBS, "state": _tagged("ndarray", data=b"", dtype="S0", shape=[4])}, "state.dtype"),
    ({**OBS, "state": _tagged("ndarray", data=b"\0" * 16, dtype="<c8", shape=[2])}, "state.dtype"),
    ({"images": [_tagged("ndarray", data=3, dtype="|u1", shape=[1])]}, "[0].data"),
]
RAW_BAD_FRAMES = [
    (b"\x82\xa5state", "frame"),  # truncated
    (b"\x91" * 2000 + b"\x00", "frame"),  # nested deeper than msgpack's stack
    (b"\x81\x81\x00\x00\x00", "frame"),  # a map as a map key
]


def _raw_bad_frames() -> list[tuple[bytes, str]]:
    return [(packb(f), field) for f, field in BAD_FRAMES] + RAW_BAD_FRAMES


@pytest.mark.parametrize("index", range(len(BAD_FRAMES) + len(RAW_BAD_FRAMES)))
def test_codec_names_the_field_of_a_frame_that_does_not_decode(index):
    from insight_core.errors import InsightError

    frame, field = _raw_bad_frames()[index]
    with pytest.raises(InsightError) as refused:
        unpackb(frame)
    assert refused.value.field == field and "\n" not in str(refused.value)


def test_a_frame_that_does_not_decode_is_a_one_line_error_frame_never_a_traceback(decider, caplog):
    """An integer over its dtype's range (an OverflowError inside numpy before) and other
    malformed msgpack-numpy frames: each an error frame naming the field, then close 1011, counted
    as a bad frame, logged as one line without a traceback; the server goes on serving."""
    caplog.set_level(logging.INFO, logger="insight_client.openpi.server")
    frames = [*_raw_bad_frames(), (b"\x93\x01\x02\x03", "observation"), ("a text frame", "observation")]
    server = PolicyServer(HelpGatedPolicy(make(), decider), "127.0.0.1", 0)
    with server.running() as port:
        for frame, field in frames:
            with _connect(port) as ws:
                ws.recv()
                ws.send(frame)
                error = ws.recv()
                assert isinstance(error, str) and error.startswith(f"InsightError: {field}: expected "), error
                assert "\n" not in error and "Traceback" not in error
                with pytest.raises(ConnectionClosed) as closed:
                    ws.recv()
                assert closed.value.rcvd.code == 1011
        with _connect(port) as ws:  # the server is fine
            ws.recv()
            ws.send(packb(OBS))
            assert unpackb(ws.recv())["insight_scored"]
    assert server.rejected["bad_frame"] == len(frames)
    records = [r for r in caplog.records if r.name == "insight_client.openpi.server"]
    assert any(r.getMessage() == "frame refused" for r in records)
    assert not any(r.exc_info or r.levelno >= logging.ERROR for r in records)
    assert "Traceback" not in caplog.text and "policy inference failed" not in caplog.text
