from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ValidationSet(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    VALIDATION_SET_UNSPECIFIED: _ClassVar[ValidationSet]
    POSITIVE: _ClassVar[ValidationSet]
    NEGATIVE: _ClassVar[ValidationSet]
VALIDATION_SET_UNSPECIFIED: ValidationSet
POSITIVE: ValidationSet
NEGATIVE: ValidationSet

class Pair(_message.Message):
    __slots__ = ("trajectory_id", "step", "obs", "action", "context")
    TRAJECTORY_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_FIELD_NUMBER: _ClassVar[int]
    trajectory_id: str
    step: int
    obs: _containers.RepeatedScalarFieldContainer[float]
    action: _containers.RepeatedScalarFieldContainer[float]
    context: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, trajectory_id: _Optional[str] = ..., step: _Optional[int] = ..., obs: _Optional[_Iterable[float]] = ..., action: _Optional[_Iterable[float]] = ..., context: _Optional[_Iterable[float]] = ...) -> None: ...

class PairScore(_message.Message):
    __slots__ = ("trajectory_id", "step", "score", "running_mean", "n_pairs", "duplicate", "pos_max", "neg_max")
    TRAJECTORY_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    RUNNING_MEAN_FIELD_NUMBER: _ClassVar[int]
    N_PAIRS_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    POS_MAX_FIELD_NUMBER: _ClassVar[int]
    NEG_MAX_FIELD_NUMBER: _ClassVar[int]
    trajectory_id: str
    step: int
    score: float
    running_mean: float
    n_pairs: int
    duplicate: bool
    pos_max: float
    neg_max: float
    def __init__(self, trajectory_id: _Optional[str] = ..., step: _Optional[int] = ..., score: _Optional[float] = ..., running_mean: _Optional[float] = ..., n_pairs: _Optional[int] = ..., duplicate: _Optional[bool] = ..., pos_max: _Optional[float] = ..., neg_max: _Optional[float] = ...) -> None: ...

class ScorePairsRequest(_message.Message):
    __slots__ = ("pairs",)
    PAIRS_FIELD_NUMBER: _ClassVar[int]
    pairs: _containers.RepeatedCompositeFieldContainer[Pair]
    def __init__(self, pairs: _Optional[_Iterable[_Union[Pair, _Mapping]]] = ...) -> None: ...

class ScorePairsResponse(_message.Message):
    __slots__ = ("scores",)
    SCORES_FIELD_NUMBER: _ClassVar[int]
    scores: _containers.RepeatedCompositeFieldContainer[PairScore]
    def __init__(self, scores: _Optional[_Iterable[_Union[PairScore, _Mapping]]] = ...) -> None: ...

class FinishTrajectoryRequest(_message.Message):
    __slots__ = ("trajectory_id",)
    TRAJECTORY_ID_FIELD_NUMBER: _ClassVar[int]
    trajectory_id: str
    def __init__(self, trajectory_id: _Optional[str] = ...) -> None: ...

class TrajectoryScore(_message.Message):
    __slots__ = ("trajectory_id", "score", "n_pairs", "rank", "in_budget", "finished", "idle_s", "station")
    TRAJECTORY_ID_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    N_PAIRS_FIELD_NUMBER: _ClassVar[int]
    RANK_FIELD_NUMBER: _ClassVar[int]
    IN_BUDGET_FIELD_NUMBER: _ClassVar[int]
    FINISHED_FIELD_NUMBER: _ClassVar[int]
    IDLE_S_FIELD_NUMBER: _ClassVar[int]
    STATION_FIELD_NUMBER: _ClassVar[int]
    trajectory_id: str
    score: float
    n_pairs: int
    rank: int
    in_budget: bool
    finished: bool
    idle_s: float
    station: str
    def __init__(self, trajectory_id: _Optional[str] = ..., score: _Optional[float] = ..., n_pairs: _Optional[int] = ..., rank: _Optional[int] = ..., in_budget: _Optional[bool] = ..., finished: _Optional[bool] = ..., idle_s: _Optional[float] = ..., station: _Optional[str] = ...) -> None: ...

class FinishTrajectoryResponse(_message.Message):
    __slots__ = ("trajectory", "n_trajectories", "budget")
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    N_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    BUDGET_FIELD_NUMBER: _ClassVar[int]
    trajectory: TrajectoryScore
    n_trajectories: int
    budget: int
    def __init__(self, trajectory: _Optional[_Union[TrajectoryScore, _Mapping]] = ..., n_trajectories: _Optional[int] = ..., budget: _Optional[int] = ...) -> None: ...

class DiscardTrajectoryRequest(_message.Message):
    __slots__ = ("trajectory_id", "if_idle_over_s")
    TRAJECTORY_ID_FIELD_NUMBER: _ClassVar[int]
    IF_IDLE_OVER_S_FIELD_NUMBER: _ClassVar[int]
    trajectory_id: str
    if_idle_over_s: float
    def __init__(self, trajectory_id: _Optional[str] = ..., if_idle_over_s: _Optional[float] = ...) -> None: ...

class DiscardTrajectoryResponse(_message.Message):
    __slots__ = ("trajectory_id", "n_pairs", "n_trajectories", "budget")
    TRAJECTORY_ID_FIELD_NUMBER: _ClassVar[int]
    N_PAIRS_FIELD_NUMBER: _ClassVar[int]
    N_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    BUDGET_FIELD_NUMBER: _ClassVar[int]
    trajectory_id: str
    n_pairs: int
    n_trajectories: int
    budget: int
    def __init__(self, trajectory_id: _Optional[str] = ..., n_pairs: _Optional[int] = ..., n_trajectories: _Optional[int] = ..., budget: _Optional[int] = ...) -> None: ...

class GetTrajectoryRequest(_message.Message):
    __slots__ = ("trajectory_id", "include_pairs", "page_size", "page_token")
    TRAJECTORY_ID_FIELD_NUMBER: _ClassVar[int]
    INCLUDE_PAIRS_FIELD_NUMBER: _ClassVar[int]
    PAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    trajectory_id: str
    include_pairs: bool
    page_size: int
    page_token: str
    def __init__(self, trajectory_id: _Optional[str] = ..., include_pairs: _Optional[bool] = ..., page_size: _Optional[int] = ..., page_token: _Optional[str] = ...) -> None: ...

class StoredPair(_message.Message):
    __slots__ = ("step", "score", "pos_max", "neg_max")
    STEP_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    POS_MAX_FIELD_NUMBER: _ClassVar[int]
    NEG_MAX_FIELD_NUMBER: _ClassVar[int]
    step: int
    score: float
    pos_max: float
    neg_max: float
    def __init__(self, step: _Optional[int] = ..., score: _Optional[float] = ..., pos_max: _Optional[float] = ..., neg_max: _Optional[float] = ...) -> None: ...

class GetTrajectoryResponse(_message.Message):
    __slots__ = ("trajectory", "pairs", "next_page_token")
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    PAIRS_FIELD_NUMBER: _ClassVar[int]
    NEXT_PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    trajectory: TrajectoryScore
    pairs: _containers.RepeatedCompositeFieldContainer[StoredPair]
    next_page_token: str
    def __init__(self, trajectory: _Optional[_Union[TrajectoryScore, _Mapping]] = ..., pairs: _Optional[_Iterable[_Union[StoredPair, _Mapping]]] = ..., next_page_token: _Optional[str] = ...) -> None: ...

class ListTrajectoriesRequest(_message.Message):
    __slots__ = ("top_n", "page_size", "page_token", "finished_only")
    TOP_N_FIELD_NUMBER: _ClassVar[int]
    PAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    FINISHED_ONLY_FIELD_NUMBER: _ClassVar[int]
    top_n: int
    page_size: int
    page_token: str
    finished_only: bool
    def __init__(self, top_n: _Optional[int] = ..., page_size: _Optional[int] = ..., page_token: _Optional[str] = ..., finished_only: _Optional[bool] = ...) -> None: ...

class ListTrajectoriesResponse(_message.Message):
    __slots__ = ("trajectories", "next_page_token", "total", "budget")
    TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    NEXT_PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    TOTAL_FIELD_NUMBER: _ClassVar[int]
    BUDGET_FIELD_NUMBER: _ClassVar[int]
    trajectories: _containers.RepeatedCompositeFieldContainer[TrajectoryScore]
    next_page_token: str
    total: int
    budget: int
    def __init__(self, trajectories: _Optional[_Iterable[_Union[TrajectoryScore, _Mapping]]] = ..., next_page_token: _Optional[str] = ..., total: _Optional[int] = ..., budget: _Optional[int] = ...) -> None: ...

class TrajectoryData(_message.Message):
    __slots__ = ("trajectory_id", "n_steps", "obs_dim", "obs", "action_dim", "action", "context_steps", "context")
    TRAJECTORY_ID_FIELD_NUMBER: _ClassVar[int]
    N_STEPS_FIELD_NUMBER: _ClassVar[int]
    OBS_DIM_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_STEPS_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_FIELD_NUMBER: _ClassVar[int]
    trajectory_id: str
    n_steps: int
    obs_dim: int
    obs: _containers.RepeatedScalarFieldContainer[float]
    action_dim: int
    action: _containers.RepeatedScalarFieldContainer[float]
    context_steps: int
    context: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, trajectory_id: _Optional[str] = ..., n_steps: _Optional[int] = ..., obs_dim: _Optional[int] = ..., obs: _Optional[_Iterable[float]] = ..., action_dim: _Optional[int] = ..., action: _Optional[_Iterable[float]] = ..., context_steps: _Optional[int] = ..., context: _Optional[_Iterable[float]] = ...) -> None: ...

class AddValidationRequest(_message.Message):
    __slots__ = ("set", "trajectory", "stored_trajectory_id", "validation_id")
    SET_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    STORED_TRAJECTORY_ID_FIELD_NUMBER: _ClassVar[int]
    VALIDATION_ID_FIELD_NUMBER: _ClassVar[int]
    set: ValidationSet
    trajectory: TrajectoryData
    stored_trajectory_id: str
    validation_id: str
    def __init__(self, set: _Optional[_Union[ValidationSet, str]] = ..., trajectory: _Optional[_Union[TrajectoryData, _Mapping]] = ..., stored_trajectory_id: _Optional[str] = ..., validation_id: _Optional[str] = ...) -> None: ...

class RemoveValidationRequest(_message.Message):
    __slots__ = ("set", "validation_id")
    SET_FIELD_NUMBER: _ClassVar[int]
    VALIDATION_ID_FIELD_NUMBER: _ClassVar[int]
    set: ValidationSet
    validation_id: str
    def __init__(self, set: _Optional[_Union[ValidationSet, str]] = ..., validation_id: _Optional[str] = ...) -> None: ...

class ValidationResponse(_message.Message):
    __slots__ = ("validation_id", "n_vectors", "n_pairs_rescored", "n_positive_trajectories", "n_negative_trajectories")
    VALIDATION_ID_FIELD_NUMBER: _ClassVar[int]
    N_VECTORS_FIELD_NUMBER: _ClassVar[int]
    N_PAIRS_RESCORED_FIELD_NUMBER: _ClassVar[int]
    N_POSITIVE_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    N_NEGATIVE_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    validation_id: str
    n_vectors: int
    n_pairs_rescored: int
    n_positive_trajectories: int
    n_negative_trajectories: int
    def __init__(self, validation_id: _Optional[str] = ..., n_vectors: _Optional[int] = ..., n_pairs_rescored: _Optional[int] = ..., n_positive_trajectories: _Optional[int] = ..., n_negative_trajectories: _Optional[int] = ...) -> None: ...

class RerankArchiveRequest(_message.Message):
    __slots__ = ("path", "obs_keys", "budget", "top_n", "chunk_trajectories")
    PATH_FIELD_NUMBER: _ClassVar[int]
    OBS_KEYS_FIELD_NUMBER: _ClassVar[int]
    BUDGET_FIELD_NUMBER: _ClassVar[int]
    TOP_N_FIELD_NUMBER: _ClassVar[int]
    CHUNK_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    path: str
    obs_keys: _containers.RepeatedScalarFieldContainer[str]
    budget: int
    top_n: int
    chunk_trajectories: int
    def __init__(self, path: _Optional[str] = ..., obs_keys: _Optional[_Iterable[str]] = ..., budget: _Optional[int] = ..., top_n: _Optional[int] = ..., chunk_trajectories: _Optional[int] = ...) -> None: ...

class RerankProgress(_message.Message):
    __slots__ = ("done_pairs", "total_pairs", "done_trajectories", "total_trajectories")
    DONE_PAIRS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_PAIRS_FIELD_NUMBER: _ClassVar[int]
    DONE_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    TOTAL_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    done_pairs: int
    total_pairs: int
    done_trajectories: int
    total_trajectories: int
    def __init__(self, done_pairs: _Optional[int] = ..., total_pairs: _Optional[int] = ..., done_trajectories: _Optional[int] = ..., total_trajectories: _Optional[int] = ...) -> None: ...

class RerankResult(_message.Message):
    __slots__ = ("ranking", "budget", "n_trajectories", "n_pairs")
    RANKING_FIELD_NUMBER: _ClassVar[int]
    BUDGET_FIELD_NUMBER: _ClassVar[int]
    N_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    N_PAIRS_FIELD_NUMBER: _ClassVar[int]
    ranking: _containers.RepeatedCompositeFieldContainer[TrajectoryScore]
    budget: int
    n_trajectories: int
    n_pairs: int
    def __init__(self, ranking: _Optional[_Iterable[_Union[TrajectoryScore, _Mapping]]] = ..., budget: _Optional[int] = ..., n_trajectories: _Optional[int] = ..., n_pairs: _Optional[int] = ...) -> None: ...

class RerankUpdate(_message.Message):
    __slots__ = ("progress", "result")
    PROGRESS_FIELD_NUMBER: _ClassVar[int]
    RESULT_FIELD_NUMBER: _ClassVar[int]
    progress: RerankProgress
    result: RerankResult
    def __init__(self, progress: _Optional[_Union[RerankProgress, _Mapping]] = ..., result: _Optional[_Union[RerankResult, _Mapping]] = ...) -> None: ...

class GetInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class GetInfoResponse(_message.Message):
    __slots__ = ("config_hash", "policy", "layers", "proj_dim", "dim", "obs_dim", "action_dim", "history", "n_positive_vectors", "n_negative_vectors", "n_positive_trajectories", "n_negative_trajectories", "n_stored_pairs", "n_trajectories", "n_open_trajectories", "budget", "checkpoint", "obs_keys", "n_discarded_trajectories", "obs_keys_default", "index_search", "max_queue", "max_batch", "max_message_bytes", "max_pairs_per_call", "rate_limit", "rate_burst", "positive_ids", "negative_ids", "queued_pairs", "open_streams", "uptime_s", "out_of_service", "store_disk_free_bytes", "stored_vectors", "n_discarded_pairs")
    CONFIG_HASH_FIELD_NUMBER: _ClassVar[int]
    POLICY_FIELD_NUMBER: _ClassVar[int]
    LAYERS_FIELD_NUMBER: _ClassVar[int]
    PROJ_DIM_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    OBS_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    N_POSITIVE_VECTORS_FIELD_NUMBER: _ClassVar[int]
    N_NEGATIVE_VECTORS_FIELD_NUMBER: _ClassVar[int]
    N_POSITIVE_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    N_NEGATIVE_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    N_STORED_PAIRS_FIELD_NUMBER: _ClassVar[int]
    N_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    N_OPEN_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    BUDGET_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    OBS_KEYS_FIELD_NUMBER: _ClassVar[int]
    N_DISCARDED_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    OBS_KEYS_DEFAULT_FIELD_NUMBER: _ClassVar[int]
    INDEX_SEARCH_FIELD_NUMBER: _ClassVar[int]
    MAX_QUEUE_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_PAIRS_PER_CALL_FIELD_NUMBER: _ClassVar[int]
    RATE_LIMIT_FIELD_NUMBER: _ClassVar[int]
    RATE_BURST_FIELD_NUMBER: _ClassVar[int]
    POSITIVE_IDS_FIELD_NUMBER: _ClassVar[int]
    NEGATIVE_IDS_FIELD_NUMBER: _ClassVar[int]
    QUEUED_PAIRS_FIELD_NUMBER: _ClassVar[int]
    OPEN_STREAMS_FIELD_NUMBER: _ClassVar[int]
    UPTIME_S_FIELD_NUMBER: _ClassVar[int]
    OUT_OF_SERVICE_FIELD_NUMBER: _ClassVar[int]
    STORE_DISK_FREE_BYTES_FIELD_NUMBER: _ClassVar[int]
    STORED_VECTORS_FIELD_NUMBER: _ClassVar[int]
    N_DISCARDED_PAIRS_FIELD_NUMBER: _ClassVar[int]
    config_hash: str
    policy: str
    layers: _containers.RepeatedScalarFieldContainer[str]
    proj_dim: int
    dim: int
    obs_dim: int
    action_dim: int
    history: int
    n_positive_vectors: int
    n_negative_vectors: int
    n_positive_trajectories: int
    n_negative_trajectories: int
    n_stored_pairs: int
    n_trajectories: int
    n_open_trajectories: int
    budget: int
    checkpoint: str
    obs_keys: _containers.RepeatedScalarFieldContainer[str]
    n_discarded_trajectories: int
    obs_keys_default: str
    index_search: str
    max_queue: int
    max_batch: int
    max_message_bytes: int
    max_pairs_per_call: int
    rate_limit: float
    rate_burst: float
    positive_ids: _containers.RepeatedScalarFieldContainer[str]
    negative_ids: _containers.RepeatedScalarFieldContainer[str]
    queued_pairs: int
    open_streams: int
    uptime_s: float
    out_of_service: str
    store_disk_free_bytes: int
    stored_vectors: str
    n_discarded_pairs: int
    def __init__(self, config_hash: _Optional[str] = ..., policy: _Optional[str] = ..., layers: _Optional[_Iterable[str]] = ..., proj_dim: _Optional[int] = ..., dim: _Optional[int] = ..., obs_dim: _Optional[int] = ..., action_dim: _Optional[int] = ..., history: _Optional[int] = ..., n_positive_vectors: _Optional[int] = ..., n_negative_vectors: _Optional[int] = ..., n_positive_trajectories: _Optional[int] = ..., n_negative_trajectories: _Optional[int] = ..., n_stored_pairs: _Optional[int] = ..., n_trajectories: _Optional[int] = ..., n_open_trajectories: _Optional[int] = ..., budget: _Optional[int] = ..., checkpoint: _Optional[str] = ..., obs_keys: _Optional[_Iterable[str]] = ..., n_discarded_trajectories: _Optional[int] = ..., obs_keys_default: _Optional[str] = ..., index_search: _Optional[str] = ..., max_queue: _Optional[int] = ..., max_batch: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., max_pairs_per_call: _Optional[int] = ..., rate_limit: _Optional[float] = ..., rate_burst: _Optional[float] = ..., positive_ids: _Optional[_Iterable[str]] = ..., negative_ids: _Optional[_Iterable[str]] = ..., queued_pairs: _Optional[int] = ..., open_streams: _Optional[int] = ..., uptime_s: _Optional[float] = ..., out_of_service: _Optional[str] = ..., store_disk_free_bytes: _Optional[int] = ..., stored_vectors: _Optional[str] = ..., n_discarded_pairs: _Optional[int] = ...) -> None: ...
