from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SecAggStep(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SECAGG_STEP_UNSPECIFIED: _ClassVar[SecAggStep]
    SECAGG_ADVERTISE: _ClassVar[SecAggStep]
    SECAGG_SHARE: _ClassVar[SecAggStep]
    SECAGG_REVEAL: _ClassVar[SecAggStep]
SECAGG_STEP_UNSPECIFIED: SecAggStep
SECAGG_ADVERTISE: SecAggStep
SECAGG_SHARE: SecAggStep
SECAGG_REVEAL: SecAggStep

class Tensor(_message.Message):
    __slots__ = ("name", "dtype", "shape", "data")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    name: str
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, name: _Optional[str] = ..., dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Group(_message.Message):
    __slots__ = ("name", "tensors")
    NAME_FIELD_NUMBER: _ClassVar[int]
    TENSORS_FIELD_NUMBER: _ClassVar[int]
    name: str
    tensors: _containers.RepeatedCompositeFieldContainer[Tensor]
    def __init__(self, name: _Optional[str] = ..., tensors: _Optional[_Iterable[_Union[Tensor, _Mapping]]] = ...) -> None: ...

class GroupSet(_message.Message):
    __slots__ = ("groups",)
    GROUPS_FIELD_NUMBER: _ClassVar[int]
    groups: _containers.RepeatedCompositeFieldContainer[Group]
    def __init__(self, groups: _Optional[_Iterable[_Union[Group, _Mapping]]] = ...) -> None: ...

class PayloadChunk(_message.Message):
    __slots__ = ("index", "total", "total_size", "sha256", "data")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    TOTAL_FIELD_NUMBER: _ClassVar[int]
    TOTAL_SIZE_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    index: int
    total: int
    total_size: int
    sha256: bytes
    data: bytes
    def __init__(self, index: _Optional[int] = ..., total: _Optional[int] = ..., total_size: _Optional[int] = ..., sha256: _Optional[bytes] = ..., data: _Optional[bytes] = ...) -> None: ...

class SpaceSpec(_message.Message):
    __slots__ = ("kind", "obs_dim", "act_dim")
    KIND_FIELD_NUMBER: _ClassVar[int]
    OBS_DIM_FIELD_NUMBER: _ClassVar[int]
    ACT_DIM_FIELD_NUMBER: _ClassVar[int]
    kind: str
    obs_dim: int
    act_dim: int
    def __init__(self, kind: _Optional[str] = ..., obs_dim: _Optional[int] = ..., act_dim: _Optional[int] = ...) -> None: ...

class Credentials(_message.Message):
    __slots__ = ("token",)
    TOKEN_FIELD_NUMBER: _ClassVar[int]
    token: str
    def __init__(self, token: _Optional[str] = ...) -> None: ...

class JoinRequest(_message.Message):
    __slots__ = ("client_id", "protocol_version", "shard_size", "env_id", "space", "credentials", "metadata", "requested_index", "expert_return")
    class MetadataEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    SHARD_SIZE_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    SPACE_FIELD_NUMBER: _ClassVar[int]
    CREDENTIALS_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    REQUESTED_INDEX_FIELD_NUMBER: _ClassVar[int]
    EXPERT_RETURN_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    protocol_version: int
    shard_size: int
    env_id: str
    space: SpaceSpec
    credentials: Credentials
    metadata: _containers.ScalarMap[str, str]
    requested_index: int
    expert_return: float
    def __init__(self, client_id: _Optional[str] = ..., protocol_version: _Optional[int] = ..., shard_size: _Optional[int] = ..., env_id: _Optional[str] = ..., space: _Optional[_Union[SpaceSpec, _Mapping]] = ..., credentials: _Optional[_Union[Credentials, _Mapping]] = ..., metadata: _Optional[_Mapping[str, str]] = ..., requested_index: _Optional[int] = ..., expert_return: _Optional[float] = ...) -> None: ...

class JoinReply(_message.Message):
    __slots__ = ("accepted", "session_id", "current_round", "local_steps", "groups", "server_protocol_version", "reason", "chunk_size", "heartbeat_interval_s", "learner_config_json", "seed", "client_index", "env_id", "aggregate", "compression_json", "privacy_json", "clip_norm")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    CURRENT_ROUND_FIELD_NUMBER: _ClassVar[int]
    LOCAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    GROUPS_FIELD_NUMBER: _ClassVar[int]
    SERVER_PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    CHUNK_SIZE_FIELD_NUMBER: _ClassVar[int]
    HEARTBEAT_INTERVAL_S_FIELD_NUMBER: _ClassVar[int]
    LEARNER_CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    CLIENT_INDEX_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    AGGREGATE_FIELD_NUMBER: _ClassVar[int]
    COMPRESSION_JSON_FIELD_NUMBER: _ClassVar[int]
    PRIVACY_JSON_FIELD_NUMBER: _ClassVar[int]
    CLIP_NORM_FIELD_NUMBER: _ClassVar[int]
    accepted: bool
    session_id: str
    current_round: int
    local_steps: int
    groups: _containers.RepeatedScalarFieldContainer[str]
    server_protocol_version: int
    reason: str
    chunk_size: int
    heartbeat_interval_s: float
    learner_config_json: str
    seed: int
    client_index: int
    env_id: str
    aggregate: str
    compression_json: str
    privacy_json: str
    clip_norm: float
    def __init__(self, accepted: _Optional[bool] = ..., session_id: _Optional[str] = ..., current_round: _Optional[int] = ..., local_steps: _Optional[int] = ..., groups: _Optional[_Iterable[str]] = ..., server_protocol_version: _Optional[int] = ..., reason: _Optional[str] = ..., chunk_size: _Optional[int] = ..., heartbeat_interval_s: _Optional[float] = ..., learner_config_json: _Optional[str] = ..., seed: _Optional[int] = ..., client_index: _Optional[int] = ..., env_id: _Optional[str] = ..., aggregate: _Optional[str] = ..., compression_json: _Optional[str] = ..., privacy_json: _Optional[str] = ..., clip_norm: _Optional[float] = ...) -> None: ...

class WaitRoundRequest(_message.Message):
    __slots__ = ("session_id", "round", "chunk_index", "wait_timeout_ms")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    CHUNK_INDEX_FIELD_NUMBER: _ClassVar[int]
    WAIT_TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    round: int
    chunk_index: int
    wait_timeout_ms: int
    def __init__(self, session_id: _Optional[str] = ..., round: _Optional[int] = ..., chunk_index: _Optional[int] = ..., wait_timeout_ms: _Optional[int] = ...) -> None: ...

class RoundChunk(_message.Message):
    __slots__ = ("ready", "round", "local_steps", "finished", "groups", "chunk", "reason", "selected", "evaluate", "secagg_context")
    READY_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    LOCAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    FINISHED_FIELD_NUMBER: _ClassVar[int]
    GROUPS_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    SELECTED_FIELD_NUMBER: _ClassVar[int]
    EVALUATE_FIELD_NUMBER: _ClassVar[int]
    SECAGG_CONTEXT_FIELD_NUMBER: _ClassVar[int]
    ready: bool
    round: int
    local_steps: int
    finished: bool
    groups: _containers.RepeatedScalarFieldContainer[str]
    chunk: PayloadChunk
    reason: str
    selected: bool
    evaluate: bool
    secagg_context: bytes
    def __init__(self, ready: _Optional[bool] = ..., round: _Optional[int] = ..., local_steps: _Optional[int] = ..., finished: _Optional[bool] = ..., groups: _Optional[_Iterable[str]] = ..., chunk: _Optional[_Union[PayloadChunk, _Mapping]] = ..., reason: _Optional[str] = ..., selected: _Optional[bool] = ..., evaluate: _Optional[bool] = ..., secagg_context: _Optional[bytes] = ...) -> None: ...

class UpdateChunk(_message.Message):
    __slots__ = ("session_id", "round", "nonce", "chunk", "metrics", "num_local_steps")
    class MetricsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    NONCE_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    METRICS_FIELD_NUMBER: _ClassVar[int]
    NUM_LOCAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    round: int
    nonce: str
    chunk: PayloadChunk
    metrics: _containers.ScalarMap[str, float]
    num_local_steps: int
    def __init__(self, session_id: _Optional[str] = ..., round: _Optional[int] = ..., nonce: _Optional[str] = ..., chunk: _Optional[_Union[PayloadChunk, _Mapping]] = ..., metrics: _Optional[_Mapping[str, float]] = ..., num_local_steps: _Optional[int] = ...) -> None: ...

class PushReply(_message.Message):
    __slots__ = ("accepted", "reason", "next_chunk_index", "complete", "duplicate")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    NEXT_CHUNK_INDEX_FIELD_NUMBER: _ClassVar[int]
    COMPLETE_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    accepted: bool
    reason: str
    next_chunk_index: int
    complete: bool
    duplicate: bool
    def __init__(self, accepted: _Optional[bool] = ..., reason: _Optional[str] = ..., next_chunk_index: _Optional[int] = ..., complete: _Optional[bool] = ..., duplicate: _Optional[bool] = ...) -> None: ...

class HeartbeatRequest(_message.Message):
    __slots__ = ("session_id", "round", "local_step", "local_steps", "env_steps", "metrics", "eval_round")
    class MetricsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    LOCAL_STEP_FIELD_NUMBER: _ClassVar[int]
    LOCAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    METRICS_FIELD_NUMBER: _ClassVar[int]
    EVAL_ROUND_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    round: int
    local_step: int
    local_steps: int
    env_steps: int
    metrics: _containers.ScalarMap[str, float]
    eval_round: int
    def __init__(self, session_id: _Optional[str] = ..., round: _Optional[int] = ..., local_step: _Optional[int] = ..., local_steps: _Optional[int] = ..., env_steps: _Optional[int] = ..., metrics: _Optional[_Mapping[str, float]] = ..., eval_round: _Optional[int] = ...) -> None: ...

class HeartbeatReply(_message.Message):
    __slots__ = ("ok", "current_round", "finished", "rejoin", "reason")
    OK_FIELD_NUMBER: _ClassVar[int]
    CURRENT_ROUND_FIELD_NUMBER: _ClassVar[int]
    FINISHED_FIELD_NUMBER: _ClassVar[int]
    REJOIN_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    ok: bool
    current_round: int
    finished: bool
    rejoin: bool
    reason: str
    def __init__(self, ok: _Optional[bool] = ..., current_round: _Optional[int] = ..., finished: _Optional[bool] = ..., rejoin: _Optional[bool] = ..., reason: _Optional[str] = ...) -> None: ...

class LeaveRequest(_message.Message):
    __slots__ = ("session_id", "reason")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    reason: str
    def __init__(self, session_id: _Optional[str] = ..., reason: _Optional[str] = ...) -> None: ...

class LeaveReply(_message.Message):
    __slots__ = ("ok",)
    OK_FIELD_NUMBER: _ClassVar[int]
    ok: bool
    def __init__(self, ok: _Optional[bool] = ...) -> None: ...

class SecAggKeys(_message.Message):
    __slots__ = ("index", "c_public", "s_public", "client_id", "certificate", "signature")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    C_PUBLIC_FIELD_NUMBER: _ClassVar[int]
    S_PUBLIC_FIELD_NUMBER: _ClassVar[int]
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    CERTIFICATE_FIELD_NUMBER: _ClassVar[int]
    SIGNATURE_FIELD_NUMBER: _ClassVar[int]
    index: int
    c_public: bytes
    s_public: bytes
    client_id: str
    certificate: bytes
    signature: bytes
    def __init__(self, index: _Optional[int] = ..., c_public: _Optional[bytes] = ..., s_public: _Optional[bytes] = ..., client_id: _Optional[str] = ..., certificate: _Optional[bytes] = ..., signature: _Optional[bytes] = ...) -> None: ...

class SecAggCiphertext(_message.Message):
    __slots__ = ("peer", "data")
    PEER_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    peer: int
    data: bytes
    def __init__(self, peer: _Optional[int] = ..., data: _Optional[bytes] = ...) -> None: ...

class SecAggTag(_message.Message):
    __slots__ = ("holder", "kind", "digest")
    HOLDER_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    DIGEST_FIELD_NUMBER: _ClassVar[int]
    holder: int
    kind: str
    digest: bytes
    def __init__(self, holder: _Optional[int] = ..., kind: _Optional[str] = ..., digest: _Optional[bytes] = ...) -> None: ...

class SecAggShareValue(_message.Message):
    __slots__ = ("owner", "value")
    OWNER_FIELD_NUMBER: _ClassVar[int]
    VALUE_FIELD_NUMBER: _ClassVar[int]
    owner: int
    value: bytes
    def __init__(self, owner: _Optional[int] = ..., value: _Optional[bytes] = ...) -> None: ...

class SecAggRequest(_message.Message):
    __slots__ = ("session_id", "round", "step", "wait_timeout_ms", "keys", "ciphertexts", "tags", "poll", "b_shares", "s_shares")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    WAIT_TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    KEYS_FIELD_NUMBER: _ClassVar[int]
    CIPHERTEXTS_FIELD_NUMBER: _ClassVar[int]
    TAGS_FIELD_NUMBER: _ClassVar[int]
    POLL_FIELD_NUMBER: _ClassVar[int]
    B_SHARES_FIELD_NUMBER: _ClassVar[int]
    S_SHARES_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    round: int
    step: SecAggStep
    wait_timeout_ms: int
    keys: SecAggKeys
    ciphertexts: _containers.RepeatedCompositeFieldContainer[SecAggCiphertext]
    tags: _containers.RepeatedCompositeFieldContainer[SecAggTag]
    poll: bool
    b_shares: _containers.RepeatedCompositeFieldContainer[SecAggShareValue]
    s_shares: _containers.RepeatedCompositeFieldContainer[SecAggShareValue]
    def __init__(self, session_id: _Optional[str] = ..., round: _Optional[int] = ..., step: _Optional[_Union[SecAggStep, str]] = ..., wait_timeout_ms: _Optional[int] = ..., keys: _Optional[_Union[SecAggKeys, _Mapping]] = ..., ciphertexts: _Optional[_Iterable[_Union[SecAggCiphertext, _Mapping]]] = ..., tags: _Optional[_Iterable[_Union[SecAggTag, _Mapping]]] = ..., poll: _Optional[bool] = ..., b_shares: _Optional[_Iterable[_Union[SecAggShareValue, _Mapping]]] = ..., s_shares: _Optional[_Iterable[_Union[SecAggShareValue, _Mapping]]] = ...) -> None: ...

class SecAggReply(_message.Message):
    __slots__ = ("ready", "abandoned", "reason", "neighbours", "threshold", "weight", "ciphertexts", "survivors")
    READY_FIELD_NUMBER: _ClassVar[int]
    ABANDONED_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    NEIGHBOURS_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    WEIGHT_FIELD_NUMBER: _ClassVar[int]
    CIPHERTEXTS_FIELD_NUMBER: _ClassVar[int]
    SURVIVORS_FIELD_NUMBER: _ClassVar[int]
    ready: bool
    abandoned: bool
    reason: str
    neighbours: _containers.RepeatedCompositeFieldContainer[SecAggKeys]
    threshold: int
    weight: int
    ciphertexts: _containers.RepeatedCompositeFieldContainer[SecAggCiphertext]
    survivors: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, ready: _Optional[bool] = ..., abandoned: _Optional[bool] = ..., reason: _Optional[str] = ..., neighbours: _Optional[_Iterable[_Union[SecAggKeys, _Mapping]]] = ..., threshold: _Optional[int] = ..., weight: _Optional[int] = ..., ciphertexts: _Optional[_Iterable[_Union[SecAggCiphertext, _Mapping]]] = ..., survivors: _Optional[_Iterable[int]] = ...) -> None: ...
