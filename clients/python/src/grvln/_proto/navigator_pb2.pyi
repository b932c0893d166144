from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class StartEpisodeRequest(_message.Message):
    __slots__ = ("episode_id", "instruction", "token_ids", "resume_token")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    TOKEN_IDS_FIELD_NUMBER: _ClassVar[int]
    RESUME_TOKEN_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    instruction: str
    token_ids: _containers.RepeatedScalarFieldContainer[int]
    resume_token: bytes
    def __init__(self, episode_id: _Optional[str] = ..., instruction: _Optional[str] = ..., token_ids: _Optional[_Iterable[int]] = ..., resume_token: _Optional[bytes] = ...) -> None: ...

class StartEpisodeResponse(_message.Message):
    __slots__ = ("episode_id", "token_ids", "tokens", "truncated", "model_name", "model_version", "max_steps", "resumed_steps", "resume_token")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    TOKEN_IDS_FIELD_NUMBER: _ClassVar[int]
    TOKENS_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    MODEL_NAME_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    MAX_STEPS_FIELD_NUMBER: _ClassVar[int]
    RESUMED_STEPS_FIELD_NUMBER: _ClassVar[int]
    RESUME_TOKEN_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    token_ids: _containers.RepeatedScalarFieldContainer[int]
    tokens: _containers.RepeatedScalarFieldContainer[str]
    truncated: bool
    model_name: str
    model_version: str
    max_steps: int
    resumed_steps: int
    resume_token: bytes
    def __init__(self, episode_id: _Optional[str] = ..., token_ids: _Optional[_Iterable[int]] = ..., tokens: _Optional[_Iterable[str]] = ..., truncated: bool = ..., model_name: _Optional[str] = ..., model_version: _Optional[str] = ..., max_steps: _Optional[int] = ..., resumed_steps: _Optional[int] = ..., resume_token: _Optional[bytes] = ...) -> None: ...

class Candidate(_message.Message):
    __slots__ = ("view_index", "heading", "elevation", "viewpoint_id")
    VIEW_INDEX_FIELD_NUMBER: _ClassVar[int]
    HEADING_FIELD_NUMBER: _ClassVar[int]
    ELEVATION_FIELD_NUMBER: _ClassVar[int]
    VIEWPOINT_ID_FIELD_NUMBER: _ClassVar[int]
    view_index: int
    heading: float
    elevation: float
    viewpoint_id: str
    def __init__(self, view_index: _Optional[int] = ..., heading: _Optional[float] = ..., elevation: _Optional[float] = ..., viewpoint_id: _Optional[str] = ...) -> None: ...

class ViewpointRef(_message.Message):
    __slots__ = ("scan", "viewpoint_id")
    SCAN_FIELD_NUMBER: _ClassVar[int]
    VIEWPOINT_ID_FIELD_NUMBER: _ClassVar[int]
    scan: str
    viewpoint_id: str
    def __init__(self, scan: _Optional[str] = ..., viewpoint_id: _Optional[str] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("features", "heading", "elevation", "candidates", "viewpoint")
    FEATURES_FIELD_NUMBER: _ClassVar[int]
    HEADING_FIELD_NUMBER: _ClassVar[int]
    ELEVATION_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    VIEWPOINT_FIELD_NUMBER: _ClassVar[int]
    features: _containers.RepeatedScalarFieldContainer[float]
    heading: float
    elevation: float
    candidates: _containers.RepeatedCompositeFieldContainer[Candidate]
    viewpoint: ViewpointRef
    def __init__(self, features: _Optional[_Iterable[float]] = ..., heading: _Optional[float] = ..., elevation: _Optional[float] = ..., candidates: _Optional[_Iterable[_Union[Candidate, _Mapping]]] = ..., viewpoint: _Optional[_Union[ViewpointRef, _Mapping]] = ...) -> None: ...

class StepRequest(_message.Message):
    __slots__ = ("episode_id", "observation", "return_attention", "step")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    RETURN_ATTENTION_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    observation: Observation
    return_attention: bool
    step: int
    def __init__(self, episode_id: _Optional[str] = ..., observation: _Optional[_Union[Observation, _Mapping]] = ..., return_attention: bool = ..., step: _Optional[int] = ...) -> None: ...

class StepResponse(_message.Message):
    __slots__ = ("episode_id", "probabilities", "action", "step", "view_probabilities", "language_attention", "action_viewpoint_id", "stop", "resume_token")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    PROBABILITIES_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    VIEW_PROBABILITIES_FIELD_NUMBER: _ClassVar[int]
    LANGUAGE_ATTENTION_FIELD_NUMBER: _ClassVar[int]
    ACTION_VIEWPOINT_ID_FIELD_NUMBER: _ClassVar[int]
    STOP_FIELD_NUMBER: _ClassVar[int]
    RESUME_TOKEN_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    probabilities: _containers.RepeatedScalarFieldContainer[float]
    action: int
    step: int
    view_probabilities: _containers.RepeatedScalarFieldContainer[float]
    language_attention: _containers.RepeatedScalarFieldContainer[float]
    action_viewpoint_id: str
    stop: bool
    resume_token: bytes
    def __init__(self, episode_id: _Optional[str] = ..., probabilities: _Optional[_Iterable[float]] = ..., action: _Optional[int] = ..., step: _Optional[int] = ..., view_probabilities: _Optional[_Iterable[float]] = ..., language_attention: _Optional[_Iterable[float]] = ..., action_viewpoint_id: _Optional[str] = ..., stop: bool = ..., resume_token: _Optional[bytes] = ...) -> None: ...

class EndEpisodeRequest(_message.Message):
    __slots__ = ("episode_id",)
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    def __init__(self, episode_id: _Optional[str] = ...) -> None: ...

class EndEpisodeResponse(_message.Message):
    __slots__ = ("episode_id", "steps")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    steps: int
    def __init__(self, episode_id: _Optional[str] = ..., steps: _Optional[int] = ...) -> None: ...

class GetModelInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "version", "trained", "checksum", "feature_size", "views", "hidden_size", "num_layers", "num_heads", "max_tokens", "vocab_size", "state_update", "config_json", "limits", "active_sessions", "session_memory_bytes", "session_store", "resume_tokens", "precision", "compute_path", "architecture", "serves_viewpoint_features")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    TRAINED_FIELD_NUMBER: _ClassVar[int]
    CHECKSUM_FIELD_NUMBER: _ClassVar[int]
    FEATURE_SIZE_FIELD_NUMBER: _ClassVar[int]
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    HIDDEN_SIZE_FIELD_NUMBER: _ClassVar[int]
    NUM_LAYERS_FIELD_NUMBER: _ClassVar[int]
    NUM_HEADS_FIELD_NUMBER: _ClassVar[int]
    MAX_TOKENS_FIELD_NUMBER: _ClassVar[int]
    VOCAB_SIZE_FIELD_NUMBER: _ClassVar[int]
    STATE_UPDATE_FIELD_NUMBER: _ClassVar[int]
    CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    ACTIVE_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    SESSION_MEMORY_BYTES_FIELD_NUMBER: _ClassVar[int]
    SESSION_STORE_FIELD_NUMBER: _ClassVar[int]
    RESUME_TOKENS_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_PATH_FIELD_NUMBER: _ClassVar[int]
    ARCHITECTURE_FIELD_NUMBER: _ClassVar[int]
    SERVES_VIEWPOINT_FEATURES_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    trained: bool
    checksum: str
    feature_size: int
    views: int
    hidden_size: int
    num_layers: int
    num_heads: int
    max_tokens: int
    vocab_size: int
    state_update: str
    config_json: str
    limits: ServerLimits
    active_sessions: int
    session_memory_bytes: int
    session_store: str
    resume_tokens: bool
    precision: str
    compute_path: str
    architecture: str
    serves_viewpoint_features: bool
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ..., trained: bool = ..., checksum: _Optional[str] = ..., feature_size: _Optional[int] = ..., views: _Optional[int] = ..., hidden_size: _Optional[int] = ..., num_layers: _Optional[int] = ..., num_heads: _Optional[int] = ..., max_tokens: _Optional[int] = ..., vocab_size: _Optional[int] = ..., state_update: _Optional[str] = ..., config_json: _Optional[str] = ..., limits: _Optional[_Union[ServerLimits, _Mapping]] = ..., active_sessions: _Optional[int] = ..., session_memory_bytes: _Optional[int] = ..., session_store: _Optional[str] = ..., resume_tokens: bool = ..., precision: _Optional[str] = ..., compute_path: _Optional[str] = ..., architecture: _Optional[str] = ..., serves_viewpoint_features: bool = ...) -> None: ...

class ServerLimits(_message.Message):
    __slots__ = ("max_sessions", "max_steps", "idle_ttl_seconds", "max_lifetime_seconds", "max_batch_size", "max_queue_delay_micros", "max_message_bytes", "max_session_memory_bytes")
    MAX_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_STEPS_FIELD_NUMBER: _ClassVar[int]
    IDLE_TTL_SECONDS_FIELD_NUMBER: _ClassVar[int]
    MAX_LIFETIME_SECONDS_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    MAX_QUEUE_DELAY_MICROS_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_SESSION_MEMORY_BYTES_FIELD_NUMBER: _ClassVar[int]
    max_sessions: int
    max_steps: int
    idle_ttl_seconds: float
    max_lifetime_seconds: float
    max_batch_size: int
    max_queue_delay_micros: int
    max_message_bytes: int
    max_session_memory_bytes: int
    def __init__(self, max_sessions: _Optional[int] = ..., max_steps: _Optional[int] = ..., idle_ttl_seconds: _Optional[float] = ..., max_lifetime_seconds: _Optional[float] = ..., max_batch_size: _Optional[int] = ..., max_queue_delay_micros: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., max_session_memory_bytes: _Optional[int] = ...) -> None: ...

class EpisodeRequest(_message.Message):
    __slots__ = ("start", "step")
    START_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    start: StartEpisodeRequest
    step: StepRequest
    def __init__(self, start: _Optional[_Union[StartEpisodeRequest, _Mapping]] = ..., step: _Optional[_Union[StepRequest, _Mapping]] = ...) -> None: ...

class EpisodeResponse(_message.Message):
    __slots__ = ("started", "step")
    STARTED_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    started: StartEpisodeResponse
    step: StepResponse
    def __init__(self, started: _Optional[_Union[StartEpisodeResponse, _Mapping]] = ..., step: _Optional[_Union[StepResponse, _Mapping]] = ...) -> None: ...
