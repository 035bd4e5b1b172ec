"""The episode state that travels with each step (`insight_server.episode_state`): sealed and
bounded, refused with its own error when missing, forged, edited, truncated, of another episode or
signed with another key (each counted), accepted after a key rotation, the generated key found
again by a restart; a retry gets the same reply by construction."""

from __future__ import annotations

import multiprocessing
import secrets

import grpc
import numpy as np
import pytest

from insight_client.grpc_client import HelpClient
from insight_client.payload import features_request
from insight_core.errors import InsightError
from insight_server.episode_state import (
    MAX_STATE_BYTES,
    EpisodeState,
    StateKeys,
    ensure_default_key,
    load_keys,
)
from insight_server.errors import OutOfOrderStep, StateForeign, StateInvalid, StateMissing, StateUnknownKey

from .conftest import make_steps

KEY = b"k" * 32


def _state(n: int = 3) -> EpisodeState:
    state = EpisodeState()
    for i, x in enumerate(make_steps(n, seed=1)):
        state = state.after(i, i == 1, 0.25 * i, lambda a, b: max(a, b), x)
    return state


def test_a_sealed_state_opens_to_itself_and_stays_small():
    state = _state()
    blob = StateKeys(KEY).seal(state, "r", "e")
    assert len(blob) <= MAX_STATE_BYTES
    assert StateKeys(KEY).open(blob, "r", "e", 3) == state
    assert state.steps == 3 and state.flags == 1 and state.first_help_step == 1
    assert state.first_help_ordinal == 2 and state.pooled_logit == 0.5 and state.last_index == 2


def _flip(blob: bytes, at: int) -> bytes:
    return blob[:at] + bytes([blob[at] ^ 1]) + blob[at + 1:]


# (case, bad bytes for robot "r" episode "e" at step 3 from a good state `b` signed by `k`, the
# error class, words in its message)
BAD = [
    ("missing", lambda b, k: b"", StateMissing, "only step 0 starts an episode without one"),
    ("forged", lambda b, k: bytes([1]) + secrets.token_bytes(len(b) - 1), StateUnknownKey, "key id"),
    ("forged with the key id", lambda b, k: b[:5] + secrets.token_bytes(len(b) - 5), StateInvalid,
     "signature does not match"),
    ("edited count", lambda b, k: _flip(b, 21), StateInvalid, "signature does not match"),
    ("edited signature", lambda b, k: _flip(b, len(b) - 1), StateInvalid, "signature does not match"),
    ("truncated", lambda b, k: b[:-5], StateInvalid, "signature does not match"),
    ("too short", lambda b, k: b[:20], StateInvalid, "bytes"),
    ("other version", lambda b, k: bytes([9]) + b[1:], StateInvalid, "version 9"),
    ("other key", lambda b, k: StateKeys(b"x" * 32).seal(_state(), "r", "e"), StateUnknownKey, "key id"),
    ("other episode", lambda b, k: k.seal(_state(), "r", "e2"), StateForeign, "another episode"),
    ("other robot", lambda b, k: k.seal(_state(), "r2", "e"), StateForeign, "another episode"),
]


@pytest.mark.parametrize(("case", "make", "error", "words"), BAD, ids=[b[0] for b in BAD])
def test_a_bad_state_is_refused_naming_episode_state(case, make, error, words):
    blob = make(StateKeys(KEY).seal(_state(), "r", "e"), StateKeys(KEY))
    with pytest.raises(error) as info:
        StateKeys(KEY).open(blob, "r", "e", 3)
    assert str(info.value).startswith("episode_state: expected") and words in str(info.value)


def test_a_step_at_or_before_the_states_last_index_is_out_of_order():
    blob = StateKeys(KEY).seal(_state(), "r", "e")
    with pytest.raises(OutOfOrderStep, match="step_index: expected > 2"):
        StateKeys(KEY).open(blob, "r", "e", 2)
    assert StateKeys(KEY).open(b"", "r", "e", 0) == EpisodeState()  # step 0 needs none
    with pytest.raises(StateMissing, match="episode's last reply"):
        StateKeys(KEY).open(b"", "r", "e", None)  # an EndEpisode needs one


def test_rotation_accepts_the_previous_key_and_signs_with_the_new():
    old, new = b"o" * 32, b"n" * 40
    blob = StateKeys(old).seal(_state(), "r", "e")
    rotated = StateKeys(new, previous=[old])
    assert rotated.open(blob, "r", "e", 3) == _state()
    resealed = rotated.seal(_state(), "r", "e")
    assert StateKeys(new).open(resealed, "r", "e", 3) == _state()
    with pytest.raises(StateUnknownKey):
        StateKeys(old).open(resealed, "r", "e", 3)


@pytest.mark.parametrize("size", [0, 31])
def test_a_short_key_is_refused(tmp_path, size):
    path = tmp_path / "key"
    path.write_bytes(b"k" * size)
    with pytest.raises(InsightError, match=f"state_key_file: expected a key of 32 .* got {size} bytes"):
        load_keys(str(path))
    with pytest.raises(InsightError, match="state_key_file: expected a readable key file"):
        load_keys(str(tmp_path / "absent"))


def _default_key(path: str, out) -> None:
    from pathlib import Path

    out.put(Path(ensure_default_key(Path(path))).read_bytes())


def test_the_generated_key_is_made_once_and_found_again(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    path = ensure_default_key()
    assert path == tmp_path / "insight" / "state.key" and len(path.read_bytes()) == 32
    blob = load_keys(None).seal(_state(), "r", "e")
    assert load_keys(None).open(blob, "r", "e", 3) == _state()  # "a restart": the same key
    # starts racing for a key that does not exist yet agree on one
    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    target = tmp_path / "race" / "state.key"
    procs = [ctx.Process(target=_default_key, args=(str(target), out)) for _ in range(3)]
    for p in procs:
        p.start()
    keys = {out.get(timeout=60) for _ in procs}
    for p in procs:
        p.join(60)
    assert keys == {target.read_bytes()}


def test_the_generated_key_cannot_be_made_is_a_clear_error(tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    with pytest.raises(InsightError, match="state_key_file: expected a key file .* give --state-key-file"):
        ensure_default_key(blocked / "insight" / "state.key")


REASONS = {StateMissing: "state_missing", StateInvalid: "state_invalid", StateUnknownKey: "state_unknown_key",
           StateForeign: "state_foreign"}


def test_bad_states_over_grpc_are_refused_counted_and_the_episode_goes_on(served):
    steps = make_steps(3, seed=4)
    with HelpClient(served.address, deadline_s=10.0) as c:
        first = c.stub.ScoreStep(features_request(steps[0], "r", "e", 0), timeout=10.0)
        assert first.episode.steps == 1
        for case, make, error, _ in BAD:
            req = features_request(steps[1], "r", "e", 1)
            req.episode_state = make(first.episode_state, served.core.keys)
            reason = REASONS[error]
            before = served.counter("insight_requests_rejected_total", reason=reason)
            with pytest.raises(grpc.RpcError) as info:
                c.stub.ScoreStep(req, timeout=10.0)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, case
            assert info.value.details().startswith("episode_state: expected"), case
            assert served.counter("insight_requests_rejected_total", reason=reason) == before + 1, case
        # nothing was lost: the real state still scores the next step
        req = features_request(steps[1], "r", "e", 1)
        req.episode_state = first.episode_state
        assert c.stub.ScoreStep(req, timeout=10.0).episode.steps == 2


def test_a_retry_with_the_same_state_gets_the_same_reply(served):
    steps = make_steps(2, seed=6)
    with HelpClient(served.address, deadline_s=10.0) as c:
        first = c.stub.ScoreStep(features_request(steps[0], "retry", "e", 0), timeout=10.0)
        req = features_request(steps[1], "retry", "e", 1)
        req.episode_state = first.episode_state
        once, twice = (c.stub.ScoreStep(req, timeout=10.0) for _ in range(2))
    assert once.logit == twice.logit and once.help == twice.help
    assert once.episode_state == twice.episode_state and once.episode == twice.episode


def test_the_sdk_carries_the_state_and_ends_with_it(served):
    steps = make_steps(4, seed=8)
    with HelpClient(served.address, deadline_s=10.0) as c:
        c.start_episode("sdk", "e", task="t")
        decisions = [c.decide(features_request(x, "sdk", "e", i)) for i, x in enumerate(steps)]
        assert all(d.scored for d in decisions)
        assert [d.reply.episode.steps for d in decisions] == [1, 2, 3, 4]
        again = c.decide(features_request(steps[3], "sdk", "e", 3))  # a retry of the last step
        assert again.logit == decisions[3].logit and again.reply.episode.steps == 4
        summary = c.end_episode("sdk", "e", "success")
    assert summary.episode.steps == 4 and summary.episode.flags == sum(d.help for d in decisions)
    assert np.isfinite([d.probability for d in decisions]).all()
