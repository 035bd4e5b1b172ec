"""The help desk's wire contract (docs/desk.md): what a request may hold and what an answer is.

Shared by the robot's side (`insight_client.desk`, which checks a request at raise time so that one
the desk would refuse fails in the caller's hands) and the desk (`insight_desk.validate`, which
checks everything that arrives). Standard library only: the desk imports it without the SDK.
"""

from __future__ import annotations

MAX_ID_CHARS = 128  # robot_id, episode_id
MAX_REASON_CHARS = 64
MAX_TASK_CHARS = 256
MAX_MODEL_VERSION_CHARS = 128
MAX_DECISIONS = 4096  # [step, probability or None, help 0/1] entries of the episode so far
MAX_NOTE_CHARS = 2000  # an operator's note
DEFAULT_MAX_FRAME_BYTES = 262_144  # the desk's --max-frame-bytes default
JPEG_MAGIC = b"\xff\xd8\xff"
ANSWERS = ("take_over", "resume", "abort")
MAX_WAIT_S = 30.0  # one long poll for an answer at most
