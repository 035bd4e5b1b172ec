"""kill -9 of a recording sidecar mid-run, driven by the fleet simulator and a scripted robot.

The real sidecar (`insight serve --record DIR`, one worker process) records while 4 simulated
robots replay episodes and one scripted robot ends episodes one by one. `--record-max-bytes`
makes segments small (max_bytes / 8 = 128 KiB), so the kill lands among closed segments and an
open one. After the scripted robot's EndEpisode calls returned for K episodes and a further
episode is half sent, the sidecar gets SIGKILL. Every episode whose EndEpisode was answered is
then read back complete (features equal to what was sent), the half-sent one is left out, and
the segment the process never closed is reported, its tail (if torn) skipped.
"""

from __future__ import annotations

import json
import os
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_core.contract import FeatureContract
from insight_core.recordings import OPEN_SUFFIX, parse_segment_name, read_recording
from insight_core.research.datasets import write_dataset
from insight_core.research.from_recordings import dataset_from_recording
from insight_core.research.records import EpisodeRecord, RolloutDataset, StepRecord
from insight_fleet.loadgen import FleetConfig, run_fleet
from insight_fleet.process import spawn_sidecar

K = 6  # scripted episodes acknowledged before the kill
MAX_BYTES = 1 << 20  # segments of max_bytes / 8 = 128 KiB; the run writes far less than 1 MiB (no rotation)


@pytest.fixture
def fleet_data(tmp_path, steps) -> Path:
    episodes = tuple(EpisodeRecord(f"ep{e}", "", "reach", "in_distribution", e % 2, "",
                                   tuple(StepRecord(i, steps[(e + i) % len(steps)], -1) for i in range(6)))
                     for e in range(8))
    return write_dataset(tmp_path / "fleet-ds", RolloutDataset(FeatureContract(), episodes))


@pytest.mark.slow
def test_kill_9_keeps_every_ended_episode_and_skips_the_torn_tail(tmp_path, checkpoint, steps, fleet_data):
    rec_dir = tmp_path / "rec"
    with spawn_sidecar(checkpoint, "--workers", "1", "--record", str(rec_dir),
                       "--record-max-bytes", str(MAX_BYTES)) as sidecar:
        address = sidecar.grpc_address
        report: dict = {}
        fleet = threading.Thread(target=lambda: report.update(run_fleet(FleetConfig(
            address, str(fleet_data), robots=4, rate_hz=40.0, duration_s=20.0, timeout_s=2.0))))
        fleet.start()
        client = HelpClient(address, deadline_s=5.0)
        client.wait_ready(10)
        sent: dict[str, list[np.ndarray]] = {}
        for e in range(K):
            xs = [steps[(3 * e + i) % len(steps)] for i in range(4 + e % 3)]
            for i, x in enumerate(xs):
                client.score(features_request(x, "scripted", f"s{e}", i, task="push"))
            client.end_episode("scripted", f"s{e}", "failure" if e % 2 else "success")
            sent[f"s{e}"] = xs
        for i in range(3):  # an episode in flight at the kill
            client.score(features_request(steps[i], "scripted", "in-flight", i, task="push"))
        for _ in range(300):  # read while it writes, until a fleet episode's end, a closed segment
            try:  # and rows in the open one after it are on disk
                rec = read_recording(rec_dir)
            except FileNotFoundError:  # a segment was closed (renamed) between listing and reading
                continue
            t = rec.table
            fleet_end = any(k == "end" and r.startswith("sim-robot") for k, r in zip(
                t["kind"].to_pylist(), t["robot_id"].to_pylist(), strict=True))
            if fleet_end and any(s.closed for s in rec.segments) and any(
                    s.rows and s.path.endswith(OPEN_SUFFIX) for s in rec.segments):
                break
            threading.Event().wait(0.1)
        os.kill(sidecar.proc.pid, signal.SIGKILL)
        assert sidecar.proc.wait(10) == -signal.SIGKILL
        client.close()
        fleet.join(60)
    rec = read_recording(rec_dir)
    ds, summary, _ = dataset_from_recording(rec)
    kept = {ep.episode_id: ep for ep in ds.episodes}
    # every scripted episode whose EndEpisode was answered: complete, features as sent
    for e, xs in sent.items():
        ep = kept[f"scripted/{e}"]
        assert [s.index for s in ep.steps] == list(range(len(xs)))
        assert all(np.array_equal(s.features, x) for s, x in zip(ep.steps, xs, strict=True))
        assert ep.outcome == (1 if int(e[1:]) % 2 else 0) and ep.task == "push"
    # the episode in flight is never kept; its steps are on disk (and counted as lacking an end)
    # unless the kill came before the writer flushed them, which a loaded machine allows
    assert "scripted/in-flight" not in kept
    kinds, episodes = rec.table["kind"].to_pylist(), rec.table["episode_id"].to_pylist()
    on_disk = [e for k, e in zip(kinds, episodes, strict=True) if k == "step" and e == "in-flight"]
    assert summary.dropped_no_end >= (1 if on_disk else 0)
    # fleet episodes: at least every one whose EndEpisode came back before the kill
    fleet_ended = sum(v for k, v in report["episodes"].items() if k.startswith("ended_"))
    fleet_kept = sum(ep.robot_id.startswith("sim-robot") for ep in ds.episodes)
    assert 1 <= fleet_ended <= fleet_kept <= fleet_ended + 4  # + at most one in flight per robot
    # closed segments, and the one the killed process never renamed, the newest: the one being
    # written (its tail, if cut, skipped; reading .open segments at every cut is
    # test_recorder's); or a complete one, when the kill fell between its end-of-stream marker
    # (then fsync) and its rename; or one holding no complete batch yet, when the kill fell
    # between a rotation and the new segment's first write. None rotated out (sequence numbers 1..n)
    def seq(s):
        return parse_segment_name(Path(s.path).name).seq

    open_segments = [s for s in rec.segments if s.path.endswith(OPEN_SUFFIX)]
    assert len(open_segments) == 1 and seq(open_segments[0]) == max(seq(s) for s in rec.segments)
    renamed = [s for s in rec.segments if not s.path.endswith(OPEN_SUFFIX)]
    assert all(s.closed for s in renamed) and len(renamed) >= 1
    assert sorted(seq(s) for s in rec.segments) == list(range(1, len(rec.segments) + 1))
    assert rec.table.num_rows == sum(s.rows for s in rec.segments)  # the open one's rows too
    print(json.dumps({"kill9": {"scripted_ended": len(sent), "scripted_recovered": sum(
        f"scripted/{e}" in kept for e in sent), "fleet_ended_acknowledged": fleet_ended,
        "fleet_recovered_complete": fleet_kept, "incomplete_dropped": summary.dropped_no_end,
        "rows": rec.table.num_rows, "bytes": sum(Path(s.path).stat().st_size for s in rec.segments),
        "segments": len(rec.segments), "open_segments": len(open_segments),
        "torn_bytes_skipped": sum(s.torn_bytes for s in rec.segments)}}))
