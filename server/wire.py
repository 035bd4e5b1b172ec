"""insight.v1 messages <-> core objects, shared by the gRPC servicer and the Zenoh bridge.

Arrays are checked against an allow-list of dtypes and their declared shape against the byte
length BEFORE `np.frombuffer`; nothing is ever unpickled.
"""

from __future__ import annotations

import math

import numpy as np

from insight_client.decision import (
    MAX_CLIENT_FAIL_SAFE_COUNT,
    MAX_CLIENT_FAIL_SAFE_ENTRIES,
    fail_safe_cause,
)
from insight_client.proto.insight.v1 import help_pb2 as pb
from insight_core.errors import InsightError
from insight_core.scoring import Scorer
from insight_server.episode_state import EpisodeState
from insight_server.errors import Failure
from insight_server.payload import FORMS, StepInput
from insight_server.service import EpisodeEnd, StepResult

_DTYPES = {pb.DTYPE_FLOAT32: np.dtype("<f4")}
# Array ranks per (form, array name).
_RANK = {"values": 2, "logits": 2, "log_normalizer": 1, "entropy": 1, "chosen_logit": 1}
REASON = {"model": pb.REASON_MODEL, "decode_failure": pb.REASON_DECODE_FAILURE,
          "fail_safe": pb.REASON_FAIL_SAFE}
SPACE = {"probability": pb.THRESHOLD_SPACE_PROBABILITY, "logit": pb.THRESHOLD_SPACE_LOGIT}
OUTCOME_IN = {pb.OUTCOME_UNSPECIFIED: "unknown", pb.OUTCOME_SUCCESS: "success",
              pb.OUTCOME_FAILURE: "failure", pb.OUTCOME_UNKNOWN: "unknown"}
OUTCOME_OUT = {"success": pb.OUTCOME_SUCCESS, "failure": pb.OUTCOME_FAILURE,
               "unknown": pb.OUTCOME_UNKNOWN}


def decode_array(msg: pb.FloatArray, field: str, rank: int) -> np.ndarray:
    """A FloatArray as a read-only numpy array, after checking dtype, rank and byte length."""
    dtype = _DTYPES.get(msg.dtype)
    if dtype is None:
        name = pb.DType.Name(msg.dtype) if msg.dtype in pb.DType.values() else str(msg.dtype)
        raise InsightError(f"{field}.dtype", "DTYPE_FLOAT32", name)
    shape = tuple(int(d) for d in msg.shape)
    if len(shape) != rank:
        shown = f"{list(shape[:8])}"[:-1] + (", ...]" if len(shape) > 8 else "]")
        raise InsightError(f"{field}.shape", f"{rank} dimensions", f"{len(shape)} dimensions {shown}")
    nbytes = math.prod(shape) * dtype.itemsize
    if len(msg.data) != nbytes:
        raise InsightError(f"{field}.data", f"{nbytes} bytes (shape {list(shape)} of {dtype.name})",
                           f"{len(msg.data)} bytes")
    return np.frombuffer(msg.data, dtype=dtype).reshape(shape)


def step_from_proto(req: pb.StepRequest) -> StepInput:
    form = req.WhichOneof("payload")
    if form is None:
        raise InsightError("payload", f"one of {list(FORMS)}", "none (missing or unknown payload form)")
    body = getattr(req, form)
    arrays = {}
    for name in (*FORMS[form][0], *FORMS[form][1]):
        if body.HasField(name):
            arrays[name] = decode_array(getattr(body, name), f"{form}.{name}", _RANK[name])
    return StepInput(req.robot_id, req.episode_id, req.step_index, req.task, req.decode_failed,
                     form, arrays, req.episode_state, client_fail_safes_from_proto(req))


def client_fail_safes_from_proto(req: pb.StepRequest) -> tuple[tuple[str, int], ...]:
    """The robot's report of its own fail-safes, summed by cause (unknown causes as "other");
    too many entries or an absurd count refuse the step, naming the field."""
    entries = req.client_fail_safes
    if len(entries) > MAX_CLIENT_FAIL_SAFE_ENTRIES:
        raise InsightError("client_fail_safes", f"at most {MAX_CLIENT_FAIL_SAFE_ENTRIES} entries",
                           f"{len(entries)} entries")
    counts: dict[str, int] = {}
    for i, entry in enumerate(entries):
        if entry.count > MAX_CLIENT_FAIL_SAFE_COUNT:
            raise InsightError(f"client_fail_safes[{i}].count", f"at most {MAX_CLIENT_FAIL_SAFE_COUNT}",
                               entry.count)
        cause = fail_safe_cause(entry.cause)
        counts[cause] = counts.get(cause, 0) + entry.count
    return tuple((c, n) for c, n in counts.items() if n)


def episode_to_proto(state: EpisodeState) -> pb.EpisodeState:
    msg = pb.EpisodeState(steps=state.steps, flags=state.flags)
    if state.first_help_step is not None:
        msg.first_help_step = state.first_help_step
    if state.pooled_logit is not None:
        msg.pooled_logit = state.pooled_logit
    return msg


def reply_to_proto(r: StepResult) -> pb.StepReply:
    return pb.StepReply(
        robot_id=r.robot_id, episode_id=r.episode_id, step_index=r.step_index,
        probability=r.probability, logit=r.logit, help=r.help, reason=REASON[r.reason],
        threshold=r.threshold, threshold_applies_to=SPACE[r.threshold_applies_to],
        model_version=r.model_version, approximate=r.approximate,
        episode=episode_to_proto(r.episode), server_seconds=r.server_seconds,
        episode_state=r.episode_state)


def error_to_proto(f: Failure) -> pb.Error:
    return pb.Error(code=f.code, message=f.message, reason=f.reason)


def steps_response_to_proto(results: list[StepResult | Failure]) -> pb.ScoreStepsResponse:
    """ScoreSteps' answer: per step, in order, its reply or why it was refused."""
    return pb.ScoreStepsResponse(results=[
        pb.ScoreStepsResult(error=error_to_proto(r)) if isinstance(r, Failure)
        else pb.ScoreStepsResult(reply=reply_to_proto(r)) for r in results])


def summary_to_proto(end: EpisodeEnd) -> pb.EpisodeSummary:
    return pb.EpisodeSummary(robot_id=end.robot_id, episode_id=end.episode_id,
                             outcome=OUTCOME_OUT[end.outcome], episode=episode_to_proto(end.episode))


def model_info_to_proto(scorer: Scorer) -> pb.ModelInfo:
    c = scorer.contract
    return pb.ModelInfo(
        version=scorer.version, kind=scorer.kind,
        contract=pb.FeatureContract(
            feature_names=list(c.feature_names), head_trim=c.head_trim, tail_trim=c.tail_trim,
            top_k=c.top_k, evidence_floor=c.evidence_floor, max_tokens=c.max_tokens,
            entropy_vocab=c.entropy_vocab),
        threshold=scorer.meta.threshold.value,
        threshold_applies_to=SPACE[scorer.meta.threshold.applies_to],
        runtime=scorer.runtime.name)


def outcome_from_proto(value: int) -> str:
    if value not in OUTCOME_IN:
        raise InsightError("outcome", f"one of {pb.Outcome.keys()}", value)
    return OUTCOME_IN[value]
