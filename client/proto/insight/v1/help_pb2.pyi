from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DTYPE_UNSPECIFIED: _ClassVar[DType]
    DTYPE_FLOAT32: _ClassVar[DType]

class Reason(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    REASON_UNSPECIFIED: _ClassVar[Reason]
    REASON_MODEL: _ClassVar[Reason]
    REASON_DECODE_FAILURE: _ClassVar[Reason]
    REASON_FAIL_SAFE: _ClassVar[Reason]

class ThresholdSpace(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    THRESHOLD_SPACE_UNSPECIFIED: _ClassVar[ThresholdSpace]
    THRESHOLD_SPACE_PROBABILITY: _ClassVar[ThresholdSpace]
    THRESHOLD_SPACE_LOGIT: _ClassVar[ThresholdSpace]

class Outcome(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    OUTCOME_UNSPECIFIED: _ClassVar[Outcome]
    OUTCOME_SUCCESS: _ClassVar[Outcome]
    OUTCOME_FAILURE: _ClassVar[Outcome]
    OUTCOME_UNKNOWN: _ClassVar[Outcome]
DTYPE_UNSPECIFIED: DType
DTYPE_FLOAT32: DType
REASON_UNSPECIFIED: Reason
REASON_MODEL: Reason
REASON_DECODE_FAILURE: Reason
REASON_FAIL_SAFE: Reason
THRESHOLD_SPACE_UNSPECIFIED: ThresholdSpace
THRESHOLD_SPACE_PROBABILITY: ThresholdSpace
THRESHOLD_SPACE_LOGIT: ThresholdSpace
OUTCOME_UNSPECIFIED: Outcome
OUTCOME_SUCCESS: Outcome
OUTCOME_FAILURE: Outcome
OUTCOME_UNKNOWN: Outcome

class FloatArray(_message.Message):
    __slots__ = ("shape", "dtype", "data")
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    shape: _containers.RepeatedScalarFieldContainer[int]
    dtype: DType
    data: bytes
    def __init__(self, shape: _Optional[_Iterable[int]] = ..., dtype: _Optional[_Union[DType, str]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Features(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: FloatArray
    def __init__(self, values: _Optional[_Union[FloatArray, _Mapping]] = ...) -> None: ...

class TopKStats(_message.Message):
    __slots__ = ("logits", "log_normalizer", "entropy", "chosen_logit")
    LOGITS_FIELD_NUMBER: _ClassVar[int]
    LOG_NORMALIZER_FIELD_NUMBER: _ClassVar[int]
    ENTROPY_FIELD_NUMBER: _ClassVar[int]
    CHOSEN_LOGIT_FIELD_NUMBER: _ClassVar[int]
    logits: FloatArray
    log_normalizer: FloatArray
    entropy: FloatArray
    chosen_logit: FloatArray
    def __init__(self, logits: _Optional[_Union[FloatArray, _Mapping]] = ..., log_normalizer: _Optional[_Union[FloatArray, _Mapping]] = ..., entropy: _Optional[_Union[FloatArray, _Mapping]] = ..., chosen_logit: _Optional[_Union[FloatArray, _Mapping]] = ...) -> None: ...

class TopKLogits(_message.Message):
    __slots__ = ("logits", "chosen_logit")
    LOGITS_FIELD_NUMBER: _ClassVar[int]
    CHOSEN_LOGIT_FIELD_NUMBER: _ClassVar[int]
    logits: FloatArray
    chosen_logit: FloatArray
    def __init__(self, logits: _Optional[_Union[FloatArray, _Mapping]] = ..., chosen_logit: _Optional[_Union[FloatArray, _Mapping]] = ...) -> None: ...

class StepRequest(_message.Message):
    __slots__ = ("robot_id", "episode_id", "step_index", "task", "decode_failed", "features", "top_k", "top_k_only", "episode_state", "client_fail_safes")
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    DECODE_FAILED_FIELD_NUMBER: _ClassVar[int]
    FEATURES_FIELD_NUMBER: _ClassVar[int]
    TOP_K_FIELD_NUMBER: _ClassVar[int]
    TOP_K_ONLY_FIELD_NUMBER: _ClassVar[int]
    EPISODE_STATE_FIELD_NUMBER: _ClassVar[int]
    CLIENT_FAIL_SAFES_FIELD_NUMBER: _ClassVar[int]
    robot_id: str
    episode_id: str
    step_index: int
    task: str
    decode_failed: bool
    features: Features
    top_k: TopKStats
    top_k_only: TopKLogits
    episode_state: bytes
    client_fail_safes: _containers.RepeatedCompositeFieldContainer[ClientFailSafe]
    def __init__(self, robot_id: _Optional[str] = ..., episode_id: _Optional[str] = ..., step_index: _Optional[int] = ..., task: _Optional[str] = ..., decode_failed: _Optional[bool] = ..., features: _Optional[_Union[Features, _Mapping]] = ..., top_k: _Optional[_Union[TopKStats, _Mapping]] = ..., top_k_only: _Optional[_Union[TopKLogits, _Mapping]] = ..., episode_state: _Optional[bytes] = ..., client_fail_safes: _Optional[_Iterable[_Union[ClientFailSafe, _Mapping]]] = ...) -> None: ...

class ClientFailSafe(_message.Message):
    __slots__ = ("cause", "count")
    CAUSE_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    cause: str
    count: int
    def __init__(self, cause: _Optional[str] = ..., count: _Optional[int] = ...) -> None: ...

class EpisodeState(_message.Message):
    __slots__ = ("steps", "flags", "first_help_step", "pooled_logit")
    STEPS_FIELD_NUMBER: _ClassVar[int]
    FLAGS_FIELD_NUMBER: _ClassVar[int]
    FIRST_HELP_STEP_FIELD_NUMBER: _ClassVar[int]
    POOLED_LOGIT_FIELD_NUMBER: _ClassVar[int]
    steps: int
    flags: int
    first_help_step: int
    pooled_logit: float
    def __init__(self, steps: _Optional[int] = ..., flags: _Optional[int] = ..., first_help_step: _Optional[int] = ..., pooled_logit: _Optional[float] = ...) -> None: ...

class StepReply(_message.Message):
    __slots__ = ("robot_id", "episode_id", "step_index", "probability", "logit", "help", "reason", "threshold", "threshold_applies_to", "model_version", "approximate", "episode", "server_seconds", "episode_state")
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    PROBABILITY_FIELD_NUMBER: _ClassVar[int]
    LOGIT_FIELD_NUMBER: _ClassVar[int]
    HELP_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_APPLIES_TO_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    APPROXIMATE_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    SERVER_SECONDS_FIELD_NUMBER: _ClassVar[int]
    EPISODE_STATE_FIELD_NUMBER: _ClassVar[int]
    robot_id: str
    episode_id: str
    step_index: int
    probability: float
    logit: float
    help: bool
    reason: Reason
    threshold: float
    threshold_applies_to: ThresholdSpace
    model_version: str
    approximate: bool
    episode: EpisodeState
    server_seconds: float
    episode_state: bytes
    def __init__(self, robot_id: _Optional[str] = ..., episode_id: _Optional[str] = ..., step_index: _Optional[int] = ..., probability: _Optional[float] = ..., logit: _Optional[float] = ..., help: _Optional[bool] = ..., reason: _Optional[_Union[Reason, str]] = ..., threshold: _Optional[float] = ..., threshold_applies_to: _Optional[_Union[ThresholdSpace, str]] = ..., model_version: _Optional[str] = ..., approximate: _Optional[bool] = ..., episode: _Optional[_Union[EpisodeState, _Mapping]] = ..., server_seconds: _Optional[float] = ..., episode_state: _Optional[bytes] = ...) -> None: ...

class StartEpisodeRequest(_message.Message):
    __slots__ = ("robot_id", "episode_id", "task")
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    robot_id: str
    episode_id: str
    task: str
    def __init__(self, robot_id: _Optional[str] = ..., episode_id: _Optional[str] = ..., task: _Optional[str] = ...) -> None: ...

class StartEpisodeReply(_message.Message):
    __slots__ = ("episode", "model_version", "episode_state")
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    EPISODE_STATE_FIELD_NUMBER: _ClassVar[int]
    episode: EpisodeState
    model_version: str
    episode_state: bytes
    def __init__(self, episode: _Optional[_Union[EpisodeState, _Mapping]] = ..., model_version: _Optional[str] = ..., episode_state: _Optional[bytes] = ...) -> None: ...

class EndEpisodeRequest(_message.Message):
    __slots__ = ("robot_id", "episode_id", "outcome", "episode_state")
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    OUTCOME_FIELD_NUMBER: _ClassVar[int]
    EPISODE_STATE_FIELD_NUMBER: _ClassVar[int]
    robot_id: str
    episode_id: str
    outcome: Outcome
    episode_state: bytes
    def __init__(self, robot_id: _Optional[str] = ..., episode_id: _Optional[str] = ..., outcome: _Optional[_Union[Outcome, str]] = ..., episode_state: _Optional[bytes] = ...) -> None: ...

class EpisodeSummary(_message.Message):
    __slots__ = ("robot_id", "episode_id", "outcome", "episode")
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    OUTCOME_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    robot_id: str
    episode_id: str
    outcome: Outcome
    episode: EpisodeState
    def __init__(self, robot_id: _Optional[str] = ..., episode_id: _Optional[str] = ..., outcome: _Optional[_Union[Outcome, str]] = ..., episode: _Optional[_Union[EpisodeState, _Mapping]] = ...) -> None: ...

class GetModelInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class FeatureContract(_message.Message):
    __slots__ = ("feature_names", "head_trim", "tail_trim", "top_k", "evidence_floor", "max_tokens", "entropy_vocab")
    FEATURE_NAMES_FIELD_NUMBER: _ClassVar[int]
    HEAD_TRIM_FIELD_NUMBER: _ClassVar[int]
    TAIL_TRIM_FIELD_NUMBER: _ClassVar[int]
    TOP_K_FIELD_NUMBER: _ClassVar[int]
    EVIDENCE_FLOOR_FIELD_NUMBER: _ClassVar[int]
    MAX_TOKENS_FIELD_NUMBER: _ClassVar[int]
    ENTROPY_VOCAB_FIELD_NUMBER: _ClassVar[int]
    feature_names: _containers.RepeatedScalarFieldContainer[str]
    head_trim: int
    tail_trim: int
    top_k: int
    evidence_floor: float
    max_tokens: int
    entropy_vocab: str
    def __init__(self, feature_names: _Optional[_Iterable[str]] = ..., head_trim: _Optional[int] = ..., tail_trim: _Optional[int] = ..., top_k: _Optional[int] = ..., evidence_floor: _Optional[float] = ..., max_tokens: _Optional[int] = ..., entropy_vocab: _Optional[str] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("version", "kind", "contract", "threshold", "threshold_applies_to", "runtime")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    CONTRACT_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_APPLIES_TO_FIELD_NUMBER: _ClassVar[int]
    RUNTIME_FIELD_NUMBER: _ClassVar[int]
    version: str
    kind: str
    contract: FeatureContract
    threshold: float
    threshold_applies_to: ThresholdSpace
    runtime: str
    def __init__(self, version: _Optional[str] = ..., kind: _Optional[str] = ..., contract: _Optional[_Union[FeatureContract, _Mapping]] = ..., threshold: _Optional[float] = ..., threshold_applies_to: _Optional[_Union[ThresholdSpace, str]] = ..., runtime: _Optional[str] = ...) -> None: ...

class ScoreStepsRequest(_message.Message):
    __slots__ = ("steps",)
    STEPS_FIELD_NUMBER: _ClassVar[int]
    steps: _containers.RepeatedCompositeFieldContainer[StepRequest]
    def __init__(self, steps: _Optional[_Iterable[_Union[StepRequest, _Mapping]]] = ...) -> None: ...

class ScoreStepsResult(_message.Message):
    __slots__ = ("reply", "error")
    REPLY_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    reply: StepReply
    error: Error
    def __init__(self, reply: _Optional[_Union[StepReply, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class ScoreStepsResponse(_message.Message):
    __slots__ = ("results",)
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    results: _containers.RepeatedCompositeFieldContainer[ScoreStepsResult]
    def __init__(self, results: _Optional[_Iterable[_Union[ScoreStepsResult, _Mapping]]] = ...) -> None: ...

class ReloadModelRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ReloadModelReply(_message.Message):
    __slots__ = ("reloaded", "model_version", "error")
    RELOADED_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    reloaded: bool
    model_version: str
    error: str
    def __init__(self, reloaded: _Optional[bool] = ..., model_version: _Optional[str] = ..., error: _Optional[str] = ...) -> None: ...

class LabelStepsRequest(_message.Message):
    __slots__ = ("robot_id", "episode_id", "first_step", "last_step", "help", "labeller")
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    FIRST_STEP_FIELD_NUMBER: _ClassVar[int]
    LAST_STEP_FIELD_NUMBER: _ClassVar[int]
    HELP_FIELD_NUMBER: _ClassVar[int]
    LABELLER_FIELD_NUMBER: _ClassVar[int]
    robot_id: str
    episode_id: str
    first_step: int
    last_step: int
    help: bool
    labeller: str
    def __init__(self, robot_id: _Optional[str] = ..., episode_id: _Optional[str] = ..., first_step: _Optional[int] = ..., last_step: _Optional[int] = ..., help: _Optional[bool] = ..., labeller: _Optional[str] = ...) -> None: ...

class LabelStepsReply(_message.Message):
    __slots__ = ("steps_labelled",)
    STEPS_LABELLED_FIELD_NUMBER: _ClassVar[int]
    steps_labelled: int
    def __init__(self, steps_labelled: _Optional[int] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message", "reason")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    code: str
    message: str
    reason: str
    def __init__(self, code: _Optional[str] = ..., message: _Optional[str] = ..., reason: _Optional[str] = ...) -> None: ...

class ZenohReply(_message.Message):
    __slots__ = ("reply", "error", "robot_id", "episode_id", "step_index")
    REPLY_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    reply: StepReply
    error: Error
    robot_id: str
    episode_id: str
    step_index: int
    def __init__(self, reply: _Optional[_Union[StepReply, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ..., robot_id: _Optional[str] = ..., episode_id: _Optional[str] = ..., step_index: _Optional[int] = ...) -> None: ...
