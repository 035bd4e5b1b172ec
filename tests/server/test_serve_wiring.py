"""`insight serve` itself with the pieces that plug into it: tokens (scoring and admin), TLS,
`--record DIR` across two worker processes, and LabelSteps taken by whichever worker.
Real processes on 127.0.0.1 port 0; throwaway certificates made at test time.
"""

from __future__ import annotations

import json
import subprocess
import sys
import urllib.request

import grpc
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_client.proto.insight.v1 import help_pb2_grpc as pb_grpc
from insight_core.recordings import read_recording
from insight_fleet.process import spawn_sidecar
from tests.server.certs import make_pki

TOKEN = "scoring-token-0123456789abcdef"
ADMIN = "admin-token-0123456789abcdef"
# Each robot scores over its own connection, which the kernel gives to either worker: with 20,
# both workers score some (all on one: p = 2 * 2**-20). Episode ends and labels go over one shared
# connection, to one worker, whichever scored the steps: the episode's state comes with the end.
ROBOTS = [f"robot-{i}" for i in range(20)]
OWN_CONNECTION = [("grpc.use_local_subchannel_pool", 1)]


def _counter(port: int, name: str, **labels: str) -> float:
    """A counter summed over the sidecar's one /metrics (every worker's samples)."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    return sum(s.value for fam in text_string_to_metric_families(text) for s in fam.samples
               if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()))


def _auth(token: str) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {token}"),)


@pytest.mark.slow
def test_tokens_recording_and_labels_across_two_workers(tmp_path, checkpoint, steps):
    (tmp_path / "token").write_text(TOKEN + "\n")
    (tmp_path / "admin").write_text(ADMIN + "\n")
    rec = tmp_path / "rec"
    with spawn_sidecar(checkpoint, "--workers", "2", "--record", str(rec),
                       "--auth-token-file", str(tmp_path / "token"),
                       "--admin-token-file", str(tmp_path / "admin")) as sc:
        with grpc.insecure_channel(sc.grpc_address) as ch:
            help_stub, label_stub = pb_grpc.HelpServiceStub(ch), pb_grpc.LabelServiceStub(ch)
            admin_stub = pb_grpc.AdminServiceStub(ch)
            req = features_request(steps[0], robot_id="robot-0", episode_id="e0", step_index=0)
            with pytest.raises(grpc.RpcError) as no_token:
                help_stub.ScoreStep(req, timeout=10)
            assert no_token.value.code() == grpc.StatusCode.UNAUTHENTICATED
            with pytest.raises(grpc.RpcError) as scoring_token_for_admin:
                admin_stub.ReloadModel(pb.ReloadModelRequest(), timeout=10, metadata=_auth(TOKEN))
            assert scoring_token_for_admin.value.code() == grpc.StatusCode.UNAUTHENTICATED

            for robot in ROBOTS:
                with grpc.insecure_channel(sc.grpc_address, options=OWN_CONNECTION) as own:
                    robot_stub = pb_grpc.HelpServiceStub(own)
                    state = b""
                    for i in range(3):
                        req = features_request(steps[i], robot_id=robot, episode_id="e0", step_index=i)
                        req.episode_state = state
                        r = robot_stub.ScoreStep(req, timeout=10, metadata=_auth(TOKEN))
                        assert np.isfinite(r.probability) and r.model_version
                        state = r.episode_state
                # over another connection, to whichever worker: the state says it all
                summary = help_stub.EndEpisode(pb.EndEpisodeRequest(robot_id=robot, episode_id="e0",
                                                                    outcome=pb.OUTCOME_FAILURE,
                                                                    episode_state=state),
                                               timeout=10, metadata=_auth(TOKEN))
                assert summary.episode.steps == 3
                reply = label_stub.LabelSteps(pb.LabelStepsRequest(
                    robot_id=robot, episode_id="e0", first_step=1, last_step=2, help=True,
                    labeller="operator-7"), timeout=10, metadata=_auth(ADMIN))
                assert reply.steps_labelled == 2
            with pytest.raises(grpc.RpcError) as backwards:  # steps are matched when recordings are joined
                label_stub.LabelSteps(pb.LabelStepsRequest(robot_id="robot-0", episode_id="e0",
                                                           first_step=2, last_step=1, help=True,
                                                           labeller="operator-7"),
                                      timeout=10, metadata=_auth(ADMIN))
            assert backwards.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert "last_step" in backwards.value.details()
        assert _counter(sc.metrics_port, "insight_requests_rejected_total", reason="unauthenticated") >= 2
    recording = read_recording(rec)  # the sidecar has stopped: every segment closed
    episodes = recording.episode_steps()
    assert sorted(r for r, _ in episodes) == sorted(ROBOTS)
    assert all(len(v) == 3 for v in episodes.values())
    workers = {p.name.split("-")[0] for p in (rec / "segments").iterdir()}
    assert len(workers) == 2, workers  # each worker wrote its own segments, the reader merged them


@pytest.mark.slow
def test_tls_listener_refuses_plaintext_and_serves_a_trusted_client(tmp_path, checkpoint, steps):
    pki = make_pki(tmp_path)
    (tmp_path / "token").write_text(TOKEN + "\n")
    with spawn_sidecar(checkpoint, "--workers", "1", "--tls-cert", str(pki.server_cert),
                       "--tls-key", str(pki.server_key),
                       "--auth-token-file", str(tmp_path / "token")) as sc:
        with grpc.insecure_channel(sc.grpc_address) as ch, pytest.raises(grpc.RpcError) as plain:
            pb_grpc.HelpServiceStub(ch).ScoreStep(features_request(steps[0], robot_id="r", episode_id="e",
                                                                   step_index=0), timeout=5)
        assert plain.value.code() == grpc.StatusCode.UNAVAILABLE
        with HelpClient(sc.grpc_address, deadline_s=10, tls=True, root_cert=str(pki.ca),
                        token=TOKEN) as client:
            d = client.decide(features_request(steps[0], robot_id="r", episode_id="e", step_index=0))
            assert d.reason == "model" and np.isfinite(d.probability)

        # the CLI takes the same credentials; without the token it is refused, in one line
        info = [sys.executable, "-m", "insight_cli.main", "client", "info", "--address",
                sc.grpc_address, "--root-cert", str(pki.ca)]
        ok = subprocess.run([*info, "--token-file", str(tmp_path / "token")], capture_output=True,
                            text=True, timeout=120)
        assert ok.returncode == 0, ok.stderr
        assert json.loads(ok.stdout)["version"].startswith("strong-")
        refused = subprocess.run(info, capture_output=True, text=True, timeout=120)
        assert refused.returncode == 1
        assert refused.stderr.strip().count("\n") == 0 and "UNAUTHENTICATED" in refused.stderr
