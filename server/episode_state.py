"""An episode's state, sealed into the bytes that travel with each step (`episode_state`).

The sidecar keeps no table of episodes. Each reply carries everything the episode's next step
needs, and that step brings it back, so any worker of any replica can score it:

    step 0 (no state) -> reply(state_1) -> step 1 (state_1) -> reply(state_2) -> ... -> EndEpisode(state_n)

`EpisodeState` is the bookkeeping (counts, first help, the weak model's pooled logit, the context
model's running means); `StateKeys.seal` packs it, bound to its robot and episode, and signs it
with HMAC-SHA256 under a key that every worker and replica shares; `StateKeys.open` checks and
unpacks it. Layout, little-endian, at most `MAX_STATE_BYTES`:

    version u8 | key id 4 B | episode tag 16 B | steps, flags, last_index, first_help_step,
    first_help_ordinal u32 x5 | pooled_logit f64 | F u8 | previous mean f64 x F | sum of means f64 x F
    | HMAC-SHA256 32 B over everything before it

`NONE_U32` (and NaN for the pooled logit) stands for "none". The episode tag is BLAKE2b-128 of
the robot and episode ids, so a state sent with another episode is told apart from an edited one.
The key id (the first 4 bytes of SHA-256 of the key) picks the current or a previous key
(rotation). Keys: `--state-key-file` (the file's bytes, at least `MIN_KEY_BYTES`), else a key
generated once into `default_key_path()` and read again by every later start.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import secrets
import struct
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from insight_core.context import StepContext
from insight_core.errors import InsightError
from insight_server.errors import OutOfOrderStep, StateForeign, StateInvalid, StateMissing, StateUnknownKey

VERSION = 1
MAX_STATE_BYTES = 256
MIN_KEY_BYTES = 32
MAX_KEY_BYTES = 4096
NONE_U32 = 0xFFFFFFFF
MAX_FEATURES = 8  # the widest context the layout holds (the contract has 4 features)
_HEAD = struct.Struct("<B4s16s")
_BODY = struct.Struct("<5IdB")
_MAC_BYTES = 32
FIELD = "episode_state"

# pool(running, new) -> new running value (the weak model's episode pooling).
PoolFn = Callable[[float, float], float]


@dataclass(frozen=True)
class EpisodeState:
    """An episode's bookkeeping after its scored steps (what replies carry and summaries read)."""

    steps: int = 0  # scored steps
    flags: int = 0  # steps that asked for help
    first_help_step: int | None = None  # step_index of the first flag
    first_help_ordinal: int | None = None  # 1-based count of scored steps up to the first flag
    pooled_logit: float | None = None  # weak model: running pooled episode logit; else None
    last_index: int | None = None  # step_index of the last scored step
    prev_mean: tuple[float, ...] = ()  # the context: the last step's mean token features
    mean_sum: tuple[float, ...] = ()  # the context: the sum of the scored steps' means

    def context(self) -> StepContext:
        """The running context a context model reads at the next step."""
        if not self.prev_mean:
            return StepContext()
        return StepContext(np.array(self.prev_mean), np.array(self.mean_sum), self.steps)

    def check_next(self, step_index: int) -> None:
        """A step may follow this state only with a later index (a retry resends the older state)."""
        if self.last_index is not None and step_index <= self.last_index:
            raise OutOfOrderStep("step_index", f"> {self.last_index} (the last step of the "
                                 f"{FIELD} sent; a retry sends the {FIELD} it sent the first time)",
                                 step_index)

    def after(self, step_index: int, help_: bool, logit: float | None, pool: PoolFn | None,
              features: np.ndarray) -> EpisodeState:
        """The state once step `step_index` (its trimmed features (T, F), its decision) is scored."""
        steps = self.steps + 1
        first, ordinal = self.first_help_step, self.first_help_ordinal
        if help_ and first is None:
            first, ordinal = step_index, steps
        pooled = self.pooled_logit
        if pool is not None and logit is not None:
            pooled = logit if pooled is None else pool(pooled, logit)
        context = self.context()
        context.observe(features)
        prev, total, _ = context.means()
        return replace(self, steps=steps, flags=self.flags + int(help_), first_help_step=first,
                       first_help_ordinal=ordinal, pooled_logit=pooled, last_index=step_index,
                       prev_mean=tuple(prev.tolist()), mean_sum=tuple(total.tolist()))


def episode_tag(robot_id: str, episode_id: str) -> bytes:
    return hashlib.blake2b(f"{robot_id}\0{episode_id}".encode(), digest_size=16).digest()


def key_id(key: bytes) -> bytes:
    return hashlib.sha256(key).digest()[:4]


def _u32(v: int | None) -> int:
    return NONE_U32 if v is None else v


def _opt(v: int) -> int | None:
    return None if v == NONE_U32 else v


class StateKeys:
    """The signing key and the previous keys still accepted (rotation)."""

    def __init__(self, current: bytes, previous: Sequence[bytes] = ()):
        for name, key in (("state_key_file", current), *(("state_previous_key_file", k) for k in previous)):
            if not MIN_KEY_BYTES <= len(key) <= MAX_KEY_BYTES:
                raise InsightError(name, f"a key of {MIN_KEY_BYTES} to {MAX_KEY_BYTES} bytes",
                                   f"{len(key)} bytes")
        self._current = (key_id(current), current)
        self._keys = {key_id(k): k for k in (*previous, current)}

    def seal(self, state: EpisodeState, robot_id: str, episode_id: str) -> bytes:
        n = len(state.prev_mean)
        if n > MAX_FEATURES or len(state.mean_sum) != n:
            raise InsightError(FIELD, f"a context of at most {MAX_FEATURES} features", n)
        kid, key = self._current
        pooled = math.nan if state.pooled_logit is None else state.pooled_logit
        body = (_HEAD.pack(VERSION, kid, episode_tag(robot_id, episode_id))
                + _BODY.pack(state.steps, state.flags, _u32(state.last_index), _u32(state.first_help_step),
                             _u32(state.first_help_ordinal), pooled, n)
                + struct.pack(f"<{2 * n}d", *state.prev_mean, *state.mean_sum))
        return body + hmac.new(key, body, hashlib.sha256).digest()

    def open(self, blob: bytes, robot_id: str, episode_id: str, step_index: int | None) -> EpisodeState:
        """The state `blob` seals for this episode, checked to come before step `step_index`
        (None: the episode's end); the empty state for step 0 without one."""
        if not blob:
            if step_index is None:
                raise StateMissing(FIELD, "the episode_state of the episode's last reply", "none")
            if step_index != 0:
                raise StateMissing(FIELD, "the episode_state of the previous reply (only step 0 "
                                   "starts an episode without one)", f"none at step_index {step_index}")
            return EpisodeState()
        fixed = _HEAD.size + _BODY.size + _MAC_BYTES
        if len(blob) > MAX_STATE_BYTES or len(blob) < fixed:
            raise StateInvalid(FIELD, f"{fixed} to {MAX_STATE_BYTES} bytes from a sidecar's reply",
                               f"{len(blob)} bytes")
        version, kid, tag = _HEAD.unpack_from(blob)
        if version != VERSION:
            raise StateInvalid(FIELD, f"state version {VERSION}", f"version {version}")
        key = self._keys.get(kid)
        if key is None:
            raise StateUnknownKey(FIELD, "a state signed with this fleet's current or previous state "
                                  "key", f"key id {kid.hex()}")
        body, mac = blob[:-_MAC_BYTES], blob[-_MAC_BYTES:]
        if not hmac.compare_digest(hmac.new(key, body, hashlib.sha256).digest(), mac):
            raise StateInvalid(FIELD, "the bytes a sidecar signed", "a state whose signature does "
                               "not match (edited, truncated or forged)")
        if not hmac.compare_digest(tag, episode_tag(robot_id, episode_id)):
            raise StateForeign(FIELD, f"the state of robot {robot_id!r} episode {episode_id!r}",
                               "the state of another episode")
        steps, flags, last, first, ordinal, pooled, n = _BODY.unpack_from(blob, _HEAD.size)
        if len(body) != _HEAD.size + _BODY.size + 16 * n:
            raise StateInvalid(FIELD, f"{_HEAD.size + _BODY.size + 16 * n + _MAC_BYTES} bytes for "
                               f"{n} context features", f"{len(blob)} bytes")
        means = struct.unpack_from(f"<{2 * n}d", blob, _HEAD.size + _BODY.size)
        state = EpisodeState(steps, flags, _opt(first), _opt(ordinal),
                             None if math.isnan(pooled) else pooled, _opt(last), means[:n], means[n:])
        if step_index is not None:
            state.check_next(step_index)
        return state


def default_key_path() -> Path:
    """Where a sidecar without `--state-key-file` keeps the key it generated."""
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "insight" / "state.key"


def _read_key(path: str | Path, field: str) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read(MAX_KEY_BYTES + 1)
    except OSError as e:
        raise InsightError(field, "a readable key file", f"{path} ({e.strerror})") from None


def ensure_default_key(path: Path | None = None) -> Path:
    """The generated key's file, written once (atomically; concurrent starts agree on one key)."""
    path = path or default_key_path()
    if path.exists():
        return path
    try:
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".state-key-")
        try:
            os.write(fd, secrets.token_bytes(MIN_KEY_BYTES))
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, path)  # fails if another start made it first: that one is the key
        except FileExistsError:
            pass
        finally:
            os.unlink(tmp)
    except OSError as e:
        raise InsightError("state_key_file", f"a key file (none given, and {path} could not be "
                           "created: give --state-key-file, as every replica must share one key)",
                           f"{e.strerror}") from None
    return path


def load_keys(key_file: str | None, previous_file: str | None = None) -> StateKeys:
    """The keys of `--state-key-file` / `--state-previous-key-file` (the generated key without one)."""
    current = _read_key(key_file or ensure_default_key(), "state_key_file")
    previous = () if previous_file is None else (_read_key(previous_file, "state_previous_key_file"),)
    return StateKeys(current, previous)
