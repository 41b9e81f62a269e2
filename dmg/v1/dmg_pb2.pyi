from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class UpAxis(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    UP_AXIS_UNSPECIFIED: _ClassVar[UpAxis]
    UP_AXIS_Y: _ClassVar[UpAxis]
    UP_AXIS_Z: _ClassVar[UpAxis]

class UsdFormat(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    USD_FORMAT_UNSPECIFIED: _ClassVar[UsdFormat]
    USD_FORMAT_USDC: _ClassVar[UsdFormat]
    USD_FORMAT_USDA: _ClassVar[UsdFormat]
UP_AXIS_UNSPECIFIED: UpAxis
UP_AXIS_Y: UpAxis
UP_AXIS_Z: UpAxis
USD_FORMAT_UNSPECIFIED: UsdFormat
USD_FORMAT_USDC: UsdFormat
USD_FORMAT_USDA: UsdFormat

class Skeleton(_message.Message):
    __slots__ = ("joint_names", "parent_indices", "rest_offsets", "root_joint_index", "up_axis", "metres_per_unit", "rotation_orders", "end_sites")
    JOINT_NAMES_FIELD_NUMBER: _ClassVar[int]
    PARENT_INDICES_FIELD_NUMBER: _ClassVar[int]
    REST_OFFSETS_FIELD_NUMBER: _ClassVar[int]
    ROOT_JOINT_INDEX_FIELD_NUMBER: _ClassVar[int]
    UP_AXIS_FIELD_NUMBER: _ClassVar[int]
    METRES_PER_UNIT_FIELD_NUMBER: _ClassVar[int]
    ROTATION_ORDERS_FIELD_NUMBER: _ClassVar[int]
    END_SITES_FIELD_NUMBER: _ClassVar[int]
    joint_names: _containers.RepeatedScalarFieldContainer[str]
    parent_indices: _containers.RepeatedScalarFieldContainer[int]
    rest_offsets: _containers.RepeatedScalarFieldContainer[float]
    root_joint_index: int
    up_axis: UpAxis
    metres_per_unit: float
    rotation_orders: _containers.RepeatedScalarFieldContainer[str]
    end_sites: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, joint_names: _Optional[_Iterable[str]] = ..., parent_indices: _Optional[_Iterable[int]] = ..., rest_offsets: _Optional[_Iterable[float]] = ..., root_joint_index: _Optional[int] = ..., up_axis: _Optional[_Union[UpAxis, str]] = ..., metres_per_unit: _Optional[float] = ..., rotation_orders: _Optional[_Iterable[str]] = ..., end_sites: _Optional[_Iterable[float]] = ...) -> None: ...

class BoneLengthVariant(_message.Message):
    __slots__ = ("index", "rest_offsets")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    REST_OFFSETS_FIELD_NUMBER: _ClassVar[int]
    index: int
    rest_offsets: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, index: _Optional[int] = ..., rest_offsets: _Optional[_Iterable[float]] = ...) -> None: ...

class Clip(_message.Message):
    __slots__ = ("name", "global_start_frame", "frame_count", "labels", "bone_length_variant", "rig_index")
    class LabelsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    NAME_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_START_FRAME_FIELD_NUMBER: _ClassVar[int]
    FRAME_COUNT_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    BONE_LENGTH_VARIANT_FIELD_NUMBER: _ClassVar[int]
    RIG_INDEX_FIELD_NUMBER: _ClassVar[int]
    name: str
    global_start_frame: int
    frame_count: int
    labels: _containers.ScalarMap[str, str]
    bone_length_variant: int
    rig_index: int
    def __init__(self, name: _Optional[str] = ..., global_start_frame: _Optional[int] = ..., frame_count: _Optional[int] = ..., labels: _Optional[_Mapping[str, str]] = ..., bone_length_variant: _Optional[int] = ..., rig_index: _Optional[int] = ...) -> None: ...

class DatabaseRig(_message.Message):
    __slots__ = ("name", "joint_count", "source", "clip_count", "skeleton")
    NAME_FIELD_NUMBER: _ClassVar[int]
    JOINT_COUNT_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    CLIP_COUNT_FIELD_NUMBER: _ClassVar[int]
    SKELETON_FIELD_NUMBER: _ClassVar[int]
    name: str
    joint_count: int
    source: str
    clip_count: int
    skeleton: Skeleton
    def __init__(self, name: _Optional[str] = ..., joint_count: _Optional[int] = ..., source: _Optional[str] = ..., clip_count: _Optional[int] = ..., skeleton: _Optional[_Union[Skeleton, _Mapping]] = ...) -> None: ...

class LabelValues(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, values: _Optional[_Iterable[str]] = ...) -> None: ...

class DescribeDatabaseRequest(_message.Message):
    __slots__ = ("omit_clips",)
    OMIT_CLIPS_FIELD_NUMBER: _ClassVar[int]
    omit_clips: bool
    def __init__(self, omit_clips: _Optional[bool] = ...) -> None: ...

class DescribeDatabaseResponse(_message.Message):
    __slots__ = ("skeleton", "fps", "frame_count", "clip_count", "clips", "label_values", "bone_length_variants", "rigs")
    class LabelValuesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: LabelValues
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[LabelValues, _Mapping]] = ...) -> None: ...
    SKELETON_FIELD_NUMBER: _ClassVar[int]
    FPS_FIELD_NUMBER: _ClassVar[int]
    FRAME_COUNT_FIELD_NUMBER: _ClassVar[int]
    CLIP_COUNT_FIELD_NUMBER: _ClassVar[int]
    CLIPS_FIELD_NUMBER: _ClassVar[int]
    LABEL_VALUES_FIELD_NUMBER: _ClassVar[int]
    BONE_LENGTH_VARIANTS_FIELD_NUMBER: _ClassVar[int]
    RIGS_FIELD_NUMBER: _ClassVar[int]
    skeleton: Skeleton
    fps: float
    frame_count: int
    clip_count: int
    clips: _containers.RepeatedCompositeFieldContainer[Clip]
    label_values: _containers.MessageMap[str, LabelValues]
    bone_length_variants: _containers.RepeatedCompositeFieldContainer[BoneLengthVariant]
    rigs: _containers.RepeatedCompositeFieldContainer[DatabaseRig]
    def __init__(self, skeleton: _Optional[_Union[Skeleton, _Mapping]] = ..., fps: _Optional[float] = ..., frame_count: _Optional[int] = ..., clip_count: _Optional[int] = ..., clips: _Optional[_Iterable[_Union[Clip, _Mapping]]] = ..., label_values: _Optional[_Mapping[str, LabelValues]] = ..., bone_length_variants: _Optional[_Iterable[_Union[BoneLengthVariant, _Mapping]]] = ..., rigs: _Optional[_Iterable[_Union[DatabaseRig, _Mapping]]] = ...) -> None: ...

class FrameReference(_message.Message):
    __slots__ = ("clip", "frame")
    CLIP_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    clip: str
    frame: int
    def __init__(self, clip: _Optional[str] = ..., frame: _Optional[int] = ...) -> None: ...

class ExplicitPose(_message.Message):
    __slots__ = ("root_position", "local_rotations")
    ROOT_POSITION_FIELD_NUMBER: _ClassVar[int]
    LOCAL_ROTATIONS_FIELD_NUMBER: _ClassVar[int]
    root_position: _containers.RepeatedScalarFieldContainer[float]
    local_rotations: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, root_position: _Optional[_Iterable[float]] = ..., local_rotations: _Optional[_Iterable[float]] = ...) -> None: ...

class Placement(_message.Message):
    __slots__ = ("x_m", "z_m", "heading_rad")
    X_M_FIELD_NUMBER: _ClassVar[int]
    Z_M_FIELD_NUMBER: _ClassVar[int]
    HEADING_RAD_FIELD_NUMBER: _ClassVar[int]
    x_m: float
    z_m: float
    heading_rad: float
    def __init__(self, x_m: _Optional[float] = ..., z_m: _Optional[float] = ..., heading_rad: _Optional[float] = ...) -> None: ...

class Keyframe(_message.Message):
    __slots__ = ("time_s", "frame_ref", "explicit_pose", "placement")
    TIME_S_FIELD_NUMBER: _ClassVar[int]
    FRAME_REF_FIELD_NUMBER: _ClassVar[int]
    EXPLICIT_POSE_FIELD_NUMBER: _ClassVar[int]
    PLACEMENT_FIELD_NUMBER: _ClassVar[int]
    time_s: float
    frame_ref: FrameReference
    explicit_pose: ExplicitPose
    placement: Placement
    def __init__(self, time_s: _Optional[float] = ..., frame_ref: _Optional[_Union[FrameReference, _Mapping]] = ..., explicit_pose: _Optional[_Union[ExplicitPose, _Mapping]] = ..., placement: _Optional[_Union[Placement, _Mapping]] = ...) -> None: ...

class LabelFilter(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, values: _Optional[_Iterable[str]] = ...) -> None: ...

class SynthesisOptions(_message.Message):
    __slots__ = ("k", "b", "max_iterations", "labels", "seed", "exclude_clips", "fps", "budget_ms", "bypass_cache")
    class LabelsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: LabelFilter
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[LabelFilter, _Mapping]] = ...) -> None: ...
    K_FIELD_NUMBER: _ClassVar[int]
    B_FIELD_NUMBER: _ClassVar[int]
    MAX_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    EXCLUDE_CLIPS_FIELD_NUMBER: _ClassVar[int]
    FPS_FIELD_NUMBER: _ClassVar[int]
    BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    BYPASS_CACHE_FIELD_NUMBER: _ClassVar[int]
    k: int
    b: int
    max_iterations: int
    labels: _containers.MessageMap[str, LabelFilter]
    seed: int
    exclude_clips: _containers.RepeatedScalarFieldContainer[str]
    fps: float
    budget_ms: float
    bypass_cache: bool
    def __init__(self, k: _Optional[int] = ..., b: _Optional[int] = ..., max_iterations: _Optional[int] = ..., labels: _Optional[_Mapping[str, LabelFilter]] = ..., seed: _Optional[int] = ..., exclude_clips: _Optional[_Iterable[str]] = ..., fps: _Optional[float] = ..., budget_ms: _Optional[float] = ..., bypass_cache: _Optional[bool] = ...) -> None: ...

class SynthesizeRequest(_message.Message):
    __slots__ = ("keyframes", "options", "pose_skeleton", "joint_map")
    class JointMapEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: RoleJoints
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[RoleJoints, _Mapping]] = ...) -> None: ...
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    POSE_SKELETON_FIELD_NUMBER: _ClassVar[int]
    JOINT_MAP_FIELD_NUMBER: _ClassVar[int]
    keyframes: _containers.RepeatedCompositeFieldContainer[Keyframe]
    options: SynthesisOptions
    pose_skeleton: Skeleton
    joint_map: _containers.MessageMap[str, RoleJoints]
    def __init__(self, keyframes: _Optional[_Iterable[_Union[Keyframe, _Mapping]]] = ..., options: _Optional[_Union[SynthesisOptions, _Mapping]] = ..., pose_skeleton: _Optional[_Union[Skeleton, _Mapping]] = ..., joint_map: _Optional[_Mapping[str, RoleJoints]] = ...) -> None: ...

class RoleJoints(_message.Message):
    __slots__ = ("joints",)
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    joints: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, joints: _Optional[_Iterable[str]] = ...) -> None: ...

class PairDiagnostics(_message.Message):
    __slots__ = ("pair_index", "connected", "iterations", "out_tree_nodes", "in_tree_nodes", "connections_found", "path_cost", "path_frames", "frames", "time_warp", "foot_skate_cm_s", "key_error_m", "search_ms", "ms", "blend_distance_m", "clips_used", "stop_reason", "budget_ms", "reason", "snap_frames", "snap_joint", "snap_ratio", "snap_at", "cached")
    PAIR_INDEX_FIELD_NUMBER: _ClassVar[int]
    CONNECTED_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    OUT_TREE_NODES_FIELD_NUMBER: _ClassVar[int]
    IN_TREE_NODES_FIELD_NUMBER: _ClassVar[int]
    CONNECTIONS_FOUND_FIELD_NUMBER: _ClassVar[int]
    PATH_COST_FIELD_NUMBER: _ClassVar[int]
    PATH_FRAMES_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    TIME_WARP_FIELD_NUMBER: _ClassVar[int]
    FOOT_SKATE_CM_S_FIELD_NUMBER: _ClassVar[int]
    KEY_ERROR_M_FIELD_NUMBER: _ClassVar[int]
    SEARCH_MS_FIELD_NUMBER: _ClassVar[int]
    MS_FIELD_NUMBER: _ClassVar[int]
    BLEND_DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    CLIPS_USED_FIELD_NUMBER: _ClassVar[int]
    STOP_REASON_FIELD_NUMBER: _ClassVar[int]
    BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    SNAP_FRAMES_FIELD_NUMBER: _ClassVar[int]
    SNAP_JOINT_FIELD_NUMBER: _ClassVar[int]
    SNAP_RATIO_FIELD_NUMBER: _ClassVar[int]
    SNAP_AT_FIELD_NUMBER: _ClassVar[int]
    CACHED_FIELD_NUMBER: _ClassVar[int]
    pair_index: int
    connected: bool
    iterations: int
    out_tree_nodes: int
    in_tree_nodes: int
    connections_found: int
    path_cost: float
    path_frames: int
    frames: int
    time_warp: float
    foot_skate_cm_s: float
    key_error_m: float
    search_ms: float
    ms: float
    blend_distance_m: float
    clips_used: _containers.RepeatedScalarFieldContainer[str]
    stop_reason: str
    budget_ms: float
    reason: str
    snap_frames: int
    snap_joint: str
    snap_ratio: float
    snap_at: _containers.RepeatedScalarFieldContainer[int]
    cached: bool
    def __init__(self, pair_index: _Optional[int] = ..., connected: _Optional[bool] = ..., iterations: _Optional[int] = ..., out_tree_nodes: _Optional[int] = ..., in_tree_nodes: _Optional[int] = ..., connections_found: _Optional[int] = ..., path_cost: _Optional[float] = ..., path_frames: _Optional[int] = ..., frames: _Optional[int] = ..., time_warp: _Optional[float] = ..., foot_skate_cm_s: _Optional[float] = ..., key_error_m: _Optional[float] = ..., search_ms: _Optional[float] = ..., ms: _Optional[float] = ..., blend_distance_m: _Optional[float] = ..., clips_used: _Optional[_Iterable[str]] = ..., stop_reason: _Optional[str] = ..., budget_ms: _Optional[float] = ..., reason: _Optional[str] = ..., snap_frames: _Optional[int] = ..., snap_joint: _Optional[str] = ..., snap_ratio: _Optional[float] = ..., snap_at: _Optional[_Iterable[int]] = ..., cached: _Optional[bool] = ...) -> None: ...

class DiagnosticValue(_message.Message):
    __slots__ = ("number_value", "int_value", "bool_value", "string_value")
    NUMBER_VALUE_FIELD_NUMBER: _ClassVar[int]
    INT_VALUE_FIELD_NUMBER: _ClassVar[int]
    BOOL_VALUE_FIELD_NUMBER: _ClassVar[int]
    STRING_VALUE_FIELD_NUMBER: _ClassVar[int]
    number_value: float
    int_value: int
    bool_value: bool
    string_value: str
    def __init__(self, number_value: _Optional[float] = ..., int_value: _Optional[int] = ..., bool_value: _Optional[bool] = ..., string_value: _Optional[str] = ...) -> None: ...

class SynthesisHeader(_message.Message):
    __slots__ = ("skeleton", "fps", "pair_count", "keyframe_count")
    SKELETON_FIELD_NUMBER: _ClassVar[int]
    FPS_FIELD_NUMBER: _ClassVar[int]
    PAIR_COUNT_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_COUNT_FIELD_NUMBER: _ClassVar[int]
    skeleton: Skeleton
    fps: float
    pair_count: int
    keyframe_count: int
    def __init__(self, skeleton: _Optional[_Union[Skeleton, _Mapping]] = ..., fps: _Optional[float] = ..., pair_count: _Optional[int] = ..., keyframe_count: _Optional[int] = ...) -> None: ...

class PairResult(_message.Message):
    __slots__ = ("pair_index", "start_frame", "frame_count", "joint_count", "local_rotations", "root_positions", "connected", "diagnostics", "compute_time_s", "pair_diagnostics")
    class DiagnosticsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: DiagnosticValue
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[DiagnosticValue, _Mapping]] = ...) -> None: ...
    PAIR_INDEX_FIELD_NUMBER: _ClassVar[int]
    START_FRAME_FIELD_NUMBER: _ClassVar[int]
    FRAME_COUNT_FIELD_NUMBER: _ClassVar[int]
    JOINT_COUNT_FIELD_NUMBER: _ClassVar[int]
    LOCAL_ROTATIONS_FIELD_NUMBER: _ClassVar[int]
    ROOT_POSITIONS_FIELD_NUMBER: _ClassVar[int]
    CONNECTED_FIELD_NUMBER: _ClassVar[int]
    DIAGNOSTICS_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_TIME_S_FIELD_NUMBER: _ClassVar[int]
    PAIR_DIAGNOSTICS_FIELD_NUMBER: _ClassVar[int]
    pair_index: int
    start_frame: int
    frame_count: int
    joint_count: int
    local_rotations: _containers.RepeatedScalarFieldContainer[float]
    root_positions: _containers.RepeatedScalarFieldContainer[float]
    connected: bool
    diagnostics: _containers.MessageMap[str, DiagnosticValue]
    compute_time_s: float
    pair_diagnostics: PairDiagnostics
    def __init__(self, pair_index: _Optional[int] = ..., start_frame: _Optional[int] = ..., frame_count: _Optional[int] = ..., joint_count: _Optional[int] = ..., local_rotations: _Optional[_Iterable[float]] = ..., root_positions: _Optional[_Iterable[float]] = ..., connected: _Optional[bool] = ..., diagnostics: _Optional[_Mapping[str, DiagnosticValue]] = ..., compute_time_s: _Optional[float] = ..., pair_diagnostics: _Optional[_Union[PairDiagnostics, _Mapping]] = ...) -> None: ...

class SynthesisSummary(_message.Message):
    __slots__ = ("pair_count", "connected_pair_count", "unconnected_pair_indices", "frame_count", "compute_time_s", "queue_time_s")
    PAIR_COUNT_FIELD_NUMBER: _ClassVar[int]
    CONNECTED_PAIR_COUNT_FIELD_NUMBER: _ClassVar[int]
    UNCONNECTED_PAIR_INDICES_FIELD_NUMBER: _ClassVar[int]
    FRAME_COUNT_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_TIME_S_FIELD_NUMBER: _ClassVar[int]
    QUEUE_TIME_S_FIELD_NUMBER: _ClassVar[int]
    pair_count: int
    connected_pair_count: int
    unconnected_pair_indices: _containers.RepeatedScalarFieldContainer[int]
    frame_count: int
    compute_time_s: float
    queue_time_s: float
    def __init__(self, pair_count: _Optional[int] = ..., connected_pair_count: _Optional[int] = ..., unconnected_pair_indices: _Optional[_Iterable[int]] = ..., frame_count: _Optional[int] = ..., compute_time_s: _Optional[float] = ..., queue_time_s: _Optional[float] = ...) -> None: ...

class SynthesizeResponse(_message.Message):
    __slots__ = ("header", "pair", "summary")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    PAIR_FIELD_NUMBER: _ClassVar[int]
    SUMMARY_FIELD_NUMBER: _ClassVar[int]
    header: SynthesisHeader
    pair: PairResult
    summary: SynthesisSummary
    def __init__(self, header: _Optional[_Union[SynthesisHeader, _Mapping]] = ..., pair: _Optional[_Union[PairResult, _Mapping]] = ..., summary: _Optional[_Union[SynthesisSummary, _Mapping]] = ...) -> None: ...

class ExportUsdRequest(_message.Message):
    __slots__ = ("keyframes", "options", "format", "pose_skeleton", "joint_map")
    class JointMapEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: RoleJoints
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[RoleJoints, _Mapping]] = ...) -> None: ...
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    POSE_SKELETON_FIELD_NUMBER: _ClassVar[int]
    JOINT_MAP_FIELD_NUMBER: _ClassVar[int]
    keyframes: _containers.RepeatedCompositeFieldContainer[Keyframe]
    options: SynthesisOptions
    format: UsdFormat
    pose_skeleton: Skeleton
    joint_map: _containers.MessageMap[str, RoleJoints]
    def __init__(self, keyframes: _Optional[_Iterable[_Union[Keyframe, _Mapping]]] = ..., options: _Optional[_Union[SynthesisOptions, _Mapping]] = ..., format: _Optional[_Union[UsdFormat, str]] = ..., pose_skeleton: _Optional[_Union[Skeleton, _Mapping]] = ..., joint_map: _Optional[_Mapping[str, RoleJoints]] = ...) -> None: ...

class ExportProgress(_message.Message):
    __slots__ = ("pair_index", "pair_count", "connected", "frame_count", "diagnostics", "compute_time_s", "pair_diagnostics")
    class DiagnosticsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: DiagnosticValue
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[DiagnosticValue, _Mapping]] = ...) -> None: ...
    PAIR_INDEX_FIELD_NUMBER: _ClassVar[int]
    PAIR_COUNT_FIELD_NUMBER: _ClassVar[int]
    CONNECTED_FIELD_NUMBER: _ClassVar[int]
    FRAME_COUNT_FIELD_NUMBER: _ClassVar[int]
    DIAGNOSTICS_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_TIME_S_FIELD_NUMBER: _ClassVar[int]
    PAIR_DIAGNOSTICS_FIELD_NUMBER: _ClassVar[int]
    pair_index: int
    pair_count: int
    connected: bool
    frame_count: int
    diagnostics: _containers.MessageMap[str, DiagnosticValue]
    compute_time_s: float
    pair_diagnostics: PairDiagnostics
    def __init__(self, pair_index: _Optional[int] = ..., pair_count: _Optional[int] = ..., connected: _Optional[bool] = ..., frame_count: _Optional[int] = ..., diagnostics: _Optional[_Mapping[str, DiagnosticValue]] = ..., compute_time_s: _Optional[float] = ..., pair_diagnostics: _Optional[_Union[PairDiagnostics, _Mapping]] = ...) -> None: ...

class ExportSummary(_message.Message):
    __slots__ = ("synthesis", "byte_count", "format")
    SYNTHESIS_FIELD_NUMBER: _ClassVar[int]
    BYTE_COUNT_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    synthesis: SynthesisSummary
    byte_count: int
    format: UsdFormat
    def __init__(self, synthesis: _Optional[_Union[SynthesisSummary, _Mapping]] = ..., byte_count: _Optional[int] = ..., format: _Optional[_Union[UsdFormat, str]] = ...) -> None: ...

class ExportUsdResponse(_message.Message):
    __slots__ = ("progress", "chunk", "summary")
    PROGRESS_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    SUMMARY_FIELD_NUMBER: _ClassVar[int]
    progress: ExportProgress
    chunk: bytes
    summary: ExportSummary
    def __init__(self, progress: _Optional[_Union[ExportProgress, _Mapping]] = ..., chunk: _Optional[bytes] = ..., summary: _Optional[_Union[ExportSummary, _Mapping]] = ...) -> None: ...
