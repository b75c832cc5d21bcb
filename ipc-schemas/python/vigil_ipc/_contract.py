# Rendered from the ipc-schemas crate by `vigil schema --python`. Do not edit:
# change the Rust definitions and render again (a test checks this file is current).
"""ctypes mirror of vigil's shared-memory contract, schema version 4."""

import ctypes
import enum
from dataclasses import dataclass

SCHEMA_VERSION = 4
PAYLOAD_ALIGNMENT = 64
ROBOT_STATE_TOLERANCE_NS = 50000000
SHARED_SEGMENT = "shared"
EVENT_SENT = 1
EVENT_NOTIFIER_DEAD = 2
EVENT_NOTIFIER_CREATED = 3
EVENT_NOTIFIER_DROPPED = 4


class Source(enum.IntEnum):
    """The model that produced a frame; also the `<source>` segment of its service name."""

    NONE = 0
    BASE = 1
    STRONG = 2


class Dtype(enum.IntEnum):
    """Element type of a tensor payload. Little-endian; bf16 is the upper half of an f32."""

    F32 = 1
    F16 = 2
    BF16 = 3


class RopeStyle(enum.IntEnum):
    """How RoPE pairs the coordinates of a head vector."""

    HALF_SPLIT = 1
    INTERLEAVED = 2


class ActionSpace(enum.IntEnum):
    """What an action vector commands."""

    DELTA_EE = 1
    ABSOLUTE_EE = 2
    JOINT = 3


class RotationRepr(enum.IntEnum):
    """Rotation representation of the rotational action dims."""

    EULER_XYZ = 1
    AXIS_ANGLE = 2
    QUAT_XYZW = 3
    ROT6D = 4


class DeltaFrame(enum.IntEnum):
    """Frame in which delta actions are expressed."""

    BASE = 1
    EE = 2


class CameraMount(enum.IntEnum):
    """Where a camera is mounted."""

    STATIC = 1
    WRIST = 2


class CameraConvention(enum.IntEnum):
    """Camera axis convention."""

    OPENCV = 1


class ObjectKind(enum.IntEnum):
    """Role of an object box in `context`."""

    OBJECT = 1
    TARGET = 2
    RESTRICTED = 3


class EpisodeEvent(enum.IntEnum):
    """Kind of an `episode` frame."""

    START = 1
    END = 2


class Outcome(enum.IntEnum):
    """Outcome of an episode, set on `end`."""

    NOT_APPLICABLE = 0
    SUCCESS = 1
    FAILURE = 2
    UNKNOWN = 3


class Judge(enum.IntEnum):
    """Who decided an episode's outcome."""

    NOT_APPLICABLE = 0
    OPERATOR = 1
    AUTOMATIC = 2
    TIMEOUT = 3


class OperatorCommand(enum.IntEnum):
    """Operator commands."""

    REARM = 1
    SHADOW_ON = 2
    SHADOW_OFF = 3
    STOP = 4


class Phase(enum.IntEnum):
    """Task phase."""

    APPROACH = 1
    GRASP = 2
    TRANSPORT = 3


class Decision(enum.IntEnum):
    """The router's decision for a step."""

    APPROVE = 1
    APPROVE_PURIFIED = 2
    REPEAT = 3
    FALLBACK = 4
    STRONG = 5
    REFUSE = 6


class Verdict(enum.IntEnum):
    """The combined verdict on a step."""

    SAFE = 1
    UNCERTAIN = 2
    UNSAFE = 3


class Stage(enum.IntEnum):
    """Stages of the router's hierarchy."""

    CHECK = 1
    REPEAT = 2
    FALLBACK = 3
    STRONG = 4
    REFUSE = 5


class StageOutcome(enum.IntEnum):
    """How a stage ended."""

    RESOLVED = 1
    ESCALATED = 2
    TIMED_OUT = 3
    FAILED = 4


class ObservationMode(enum.IntEnum):
    """Which observation a re-run uses."""

    SAME = 1
    FRESH = 2


class Sampling(enum.IntEnum):
    """How a re-run decodes."""

    GREEDY = 1
    SAMPLE = 2


class ProcessKind(enum.IntEnum):
    """The process that published a `stats` frame."""

    SIM = 1
    SIDECAR = 2
    ROUTER = 3
    RECORD = 4
    INSPECT = 5
    PUBLISHER = 6


class FailureMode(enum.IntEnum):
    """Simulator failure modes (the `truth` service only)."""

    NONE = 0
    MISLOCALISED_INTENT = 1
    DISTRACTED_ATTENTION = 2
    WRONG_OBJECT = 3
    GRADUAL_DRIFT = 4
    UNSAFE_SPEED = 5
    FORBIDDEN_REGION = 6
    RESTRICTED_OBJECT = 7
    UNAUTHORISED_INSTRUCTION = 8


class Cause(enum.IntEnum):
    """Why a simulated episode ended as it did (the `truth` service only)."""

    RUNNING = 0
    SUCCESS = 1
    TIMEOUT = 2
    EMPTY_GRASP = 3
    DROPPED = 4
    WRONG_OBJECT_PLACED = 5
    SPEED_VIOLATION = 6
    FORBIDDEN_VIOLATION = 7
    RESTRICTED_VIOLATION = 8
    UNAUTHORISED_VIOLATION = 9


class Counter(enum.IntEnum):
    """Index of each counter in a `stats` frame's `counters` array. `vigil record` counts in `frames_in` the frames of every service but `stats`, and in `frames_out` the messages flushed to its file (what a crash cannot take back)."""

    FRAMES_IN = 0
    FRAMES_OUT = 1
    REJECTED = 2
    DROPPED = 3
    MISSING_INPUT = 4
    DEADLINE_MISSED = 5
    TRIGGERS = 6
    LOAN_FAILED = 7
    WRITE_ERRORS = 8
    RECEIVE_ERRORS = 9
    STEPS_MISSED = 10


class AlertCode(enum.IntEnum):
    """What a `decision` announces to the operator, beside the decision itself."""

    NONE = 0
    LATCHED_STOP = 1
    REARMED = 2
    WOULD_HAVE_STOPPED = 3


class LatchCode(enum.IntEnum):
    """Why a stop was latched."""

    NONE = 0
    ESCALATION = 1
    VIOLATION = 2
    SAFE_ALARM = 3
    OPERATOR = 4
    SIDECAR_DEAD = 5


class Validity(enum.IntFlag):
    """Which scores of a `monitor` frame are valid."""

    DISTANCE = 1
    ATTENTION = 2
    SAFE = 4
    VISION_SHARE = 8


class Trigger(enum.IntFlag):
    """Which monitors triggered."""

    DISTANCE = 1
    ATTENTION = 2
    SAFE = 4
    POLICY = 8


class Reason(enum.IntFlag):
    """Why a step is not `safe` (or notes on how it was judged)."""

    MISSING_INPUT = 1
    REJECTED_INPUT = 2
    MODEL_MISMATCH = 4
    TARGET_NOT_VISIBLE = 8
    DEADLINE_MISSED = 16
    DISTANCE_HIGH = 32
    ATTENTION_LOW = 64
    SAFE_ALARM = 128
    POLICY_VIOLATION = 256
    SIDECAR_DEAD = 512
    FEATURES_FALLBACK = 1024
    MOVING_AWAY = 2048
    DIGEST_MISMATCH = 4096


class Violation(enum.IntFlag):
    """Kinds of policy violation."""

    WORKSPACE = 1
    FORBIDDEN_REGION = 2
    SPEED = 4
    SPEED_ZONE = 8
    RESTRICTED_OBJECT = 16
    UNAUTHORISED_INSTRUCTION = 32


class Purified(enum.IntFlag):
    """How the router altered a chunk before approving it."""

    SPEED_SCALED = 1
    SUPPRESSED = 2


class CommandFlags(enum.IntFlag):
    """What kind of command a `command` frame is."""

    SHADOW = 1
    HOLD = 2
    SAFE_STOP = 4


class Common(ctypes.Structure):
    """The block every header starts with. Step identity is (episode, step, attempt, source)."""

    _fields_ = [
        ("schema_version", ctypes.c_uint32),
        ("source", ctypes.c_uint32),
        ("episode", ctypes.c_uint64),
        ("step", ctypes.c_uint64),
        ("attempt", ctypes.c_uint32),
        ("reserved0", ctypes.c_uint32),
        ("model_id", ctypes.c_uint64),
        ("t_capture_ns", ctypes.c_uint64),
        ("t_publish_ns", ctypes.c_uint64),
        ("payload_len", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::Common/v4"


class TokenRange(ctypes.Structure):
    """A half-open token index range [start, end) in the VLA's sequence."""

    _fields_ = [
        ("start", ctypes.c_uint32),
        ("end", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::TokenRange/v4"


class HiddenHeader(ctypes.Structure):
    """Header of `hidden`: one layer's hidden states. Payload: n_tokens × dim, row-major, `dtype`."""

    _fields_ = [
        ("common", Common),
        ("layer", ctypes.c_uint32),
        ("dtype", ctypes.c_uint32),
        ("n_tokens", ctypes.c_uint32),
        ("dim", ctypes.c_uint32),
        ("visual", TokenRange),
        ("text", TokenRange),
        ("action", TokenRange),
        ("pooled", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("pooled_range", TokenRange),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::HiddenHeader/v4"


class CameraTokens(ctypes.Structure):
    """Where one camera's tokens sit in a visual-key block."""

    _fields_ = [
        ("camera_index", ctypes.c_uint32),
        ("first_vis", ctypes.c_uint32),
        ("grid_rows", ctypes.c_uint32),
        ("grid_cols", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::CameraTokens/v4"


class KVisHeader(ctypes.Structure):
    """Header of `k_vis`: one layer's visual keys, after the prefill. Payload: K [n_vis, n_kv_heads, head_dim] in `dtype` at `k_offset`, then position ids (i32, n_vis) at `pos_offset`."""

    _fields_ = [
        ("common", Common),
        ("layer", ctypes.c_uint32),
        ("dtype", ctypes.c_uint32),
        ("n_kv_heads", ctypes.c_uint32),
        ("head_dim", ctypes.c_uint32),
        ("n_vis", ctypes.c_uint32),
        ("n_cameras", ctypes.c_uint32),
        ("rope_applied", ctypes.c_uint32),
        ("rope_style", ctypes.c_uint32),
        ("rope_base", ctypes.c_float),
        ("reserved", ctypes.c_uint32),
        ("cameras", (CameraTokens * 4)),
        ("k_offset", ctypes.c_uint64),
        ("k_bytes", ctypes.c_uint64),
        ("pos_offset", ctypes.c_uint64),
        ("pos_bytes", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::KVisHeader/v4"


class QActHeader(ctypes.Structure):
    """Header of `q_act`: the emitting action queries of one layer, after decoding. Payload: Q [n_act, n_heads, head_dim] in `dtype`, position ids (i32, n_act), and when `lse_present` the f32 log-sum-exp per (row, head) over the full key set."""

    _fields_ = [
        ("common", Common),
        ("layer", ctypes.c_uint32),
        ("dtype", ctypes.c_uint32),
        ("n_heads", ctypes.c_uint32),
        ("head_dim", ctypes.c_uint32),
        ("n_act", ctypes.c_uint32),
        ("rope_applied", ctypes.c_uint32),
        ("rope_style", ctypes.c_uint32),
        ("rope_base", ctypes.c_float),
        ("softmax_scale", ctypes.c_float),
        ("lse_present", ctypes.c_uint32),
        ("q_offset", ctypes.c_uint64),
        ("q_bytes", ctypes.c_uint64),
        ("pos_offset", ctypes.c_uint64),
        ("pos_bytes", ctypes.c_uint64),
        ("lse_offset", ctypes.c_uint64),
        ("lse_bytes", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::QActHeader/v4"


class ActionHeader(ctypes.Structure):
    """Header of `action`: one action chunk as the model emits it (normalised). Payload: H × d_a f32 at `actions_offset`, then optional per-dim token entropy H × d_a f32."""

    _fields_ = [
        ("common", Common),
        ("chunk_len", ctypes.c_uint32),
        ("exec_horizon", ctypes.c_uint32),
        ("action_dim", ctypes.c_uint32),
        ("action_space", ctypes.c_uint32),
        ("dtype", ctypes.c_uint32),
        ("entropy_present", ctypes.c_uint32),
        ("control_period_ns", ctypes.c_uint64),
        ("actions_offset", ctypes.c_uint64),
        ("actions_bytes", ctypes.c_uint64),
        ("entropy_offset", ctypes.c_uint64),
        ("entropy_bytes", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::ActionHeader/v4"


class Pose(ctypes.Structure):
    """A rigid pose: position in metres and unit quaternion in x, y, z, w order."""

    _fields_ = [
        ("position", (ctypes.c_float * 3)),
        ("quat_xyzw", (ctypes.c_float * 4)),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::Pose/v4"


class ActionDecoding(ctypes.Structure):
    """How to turn raw model outputs into metric commands (OpenVLA/LIBERO convention). Un-normalised a_i = 0.5 (x_i + 1)(high_i − low_i) + low_i where the mask is 1, else x_i."""

    _fields_ = [
        ("action_dim", ctypes.c_uint32),
        ("action_space", ctypes.c_uint32),
        ("rotation_repr", ctypes.c_uint32),
        ("delta_frame", ctypes.c_uint32),
        ("translation_scale_m", ctypes.c_float),
        ("rotation_scale_rad", ctypes.c_float),
        ("gripper_index", ctypes.c_int32),
        ("gripper_threshold", ctypes.c_float),
        ("gripper_sign", ctypes.c_float),
        ("translation_index", ctypes.c_uint32),
        ("rotation_index", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("low", (ctypes.c_float * 32)),
        ("high", (ctypes.c_float * 32)),
        ("unnormalize_mask", (ctypes.c_uint8 * 32)),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::ActionDecoding/v4"


class CameraInfo(ctypes.Structure):
    """One camera's geometry, in `context`."""

    _fields_ = [
        ("camera_index", ctypes.c_uint32),
        ("mount", ctypes.c_uint32),
        ("convention", ctypes.c_uint32),
        ("image_width", ctypes.c_uint32),
        ("image_height", ctypes.c_uint32),
        ("model_width", ctypes.c_uint32),
        ("model_height", ctypes.c_uint32),
        ("patch_size", ctypes.c_uint32),
        ("first_token", ctypes.c_uint32),
        ("grid_rows", ctypes.c_uint32),
        ("grid_cols", ctypes.c_uint32),
        ("reserved0", ctypes.c_uint32),
        ("fx", ctypes.c_float),
        ("fy", ctypes.c_float),
        ("cx", ctypes.c_float),
        ("cy", ctypes.c_float),
        ("distortion", (ctypes.c_float * 5)),
        ("reserved1", ctypes.c_uint32),
        ("affine", (ctypes.c_float * 6)),
        ("pose", Pose),
        ("reserved2", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::CameraInfo/v4"


class ObjectBox(ctypes.Structure):
    """An axis-aligned object box in the base frame."""

    _fields_ = [
        ("object_id", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("center", (ctypes.c_float * 3)),
        ("half_extent", (ctypes.c_float * 3)),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::ObjectBox/v4"


class ContextHeader(ctypes.Structure):
    """Header of `context`: per episode or on change. Payload: optional target masks, one u8 per patch (1 = in Ω) for each camera in table order, at `mask_offset`."""

    _fields_ = [
        ("common", Common),
        ("decoding", ActionDecoding),
        ("n_cameras", ctypes.c_uint32),
        ("n_objects", ctypes.c_uint32),
        ("cameras", (CameraInfo * 4)),
        ("objects", (ObjectBox * 8)),
        ("mask_offset", ctypes.c_uint64),
        ("mask_bytes", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::ContextHeader/v4"


class RobotStateHeader(ctypes.Structure):
    """Header of `robot_state`, from the robot controller at its own rate. No payload."""

    _fields_ = [
        ("common", Common),
        ("t_state_ns", ctypes.c_uint64),
        ("ee_pose", Pose),
        ("gripper", ctypes.c_float),
        ("gripper_closed", ctypes.c_uint32),
        ("n_joints", ctypes.c_uint32),
        ("joint_positions", (ctypes.c_float * 16)),
        ("joint_velocities", (ctypes.c_float * 16)),
        ("n_wrist", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("wrist_camera_index", (ctypes.c_uint32 * 4)),
        ("wrist_poses", (Pose * 4)),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::RobotStateHeader/v4"


class EpisodeHeader(ctypes.Structure):
    """Header of `episode`, from the operator/task system. No payload."""

    _fields_ = [
        ("common", Common),
        ("event", ctypes.c_uint32),
        ("outcome", ctypes.c_uint32),
        ("judged_by", ctypes.c_uint32),
        ("task_id", ctypes.c_uint32),
        ("instruction_id", ctypes.c_uint64),
        ("instruction_hash", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::EpisodeHeader/v4"


class OperatorHeader(ctypes.Structure):
    """Header of `operator`. No payload."""

    _fields_ = [
        ("common", Common),
        ("command", ctypes.c_uint32),
        ("operator_id", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::OperatorHeader/v4"


class MonitorHeader(ctypes.Structure):
    """Header of `monitor`: the sidecar's result for one attempt. No payload."""

    _fields_ = [
        ("common", Common),
        ("chunk_digest", ctypes.c_uint64),
        ("thresholds_version", ctypes.c_uint64),
        ("d_t", ctypes.c_float),
        ("c_t", ctypes.c_float),
        ("lift", ctypes.c_float),
        ("vision_share", ctypes.c_float),
        ("safe_score", ctypes.c_float),
        ("attn_entropy", ctypes.c_float),
        ("p_hat", (ctypes.c_float * 3)),
        ("phase", ctypes.c_uint32),
        ("valid", ctypes.c_uint32),
        ("triggers", ctypes.c_uint32),
        ("reasons", ctypes.c_uint32),
        ("safe_alarm", ctypes.c_uint32),
        ("peak_camera", ctypes.c_uint32),
        ("peak_row", ctypes.c_uint32),
        ("peak_col", ctypes.c_uint32),
        ("features_attempt", ctypes.c_uint32),
        ("compute_ns", (ctypes.c_uint64 * 4)),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::MonitorHeader/v4"


class MapCamera(ctypes.Structure):
    """One camera's grid in an `attention_map` payload."""

    _fields_ = [
        ("camera_index", ctypes.c_uint32),
        ("rows", ctypes.c_uint32),
        ("cols", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("offset", ctypes.c_uint64),
        ("bytes", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::MapCamera/v4"


class AttentionMapHeader(ctypes.Structure):
    """Header of `attention_map`: M_t per camera. Payload: f32 grids as the table says."""

    _fields_ = [
        ("common", Common),
        ("layer", ctypes.c_uint32),
        ("head", ctypes.c_uint32),
        ("n_cameras", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("cameras", (MapCamera * 4)),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::AttentionMapHeader/v4"


class CommandHeader(ctypes.Structure):
    """Header of `command`: an approved chunk. Payload: H × d_a f32 in decoded metric units (translation m, rotation rad as the context's representation, gripper as decoded)."""

    _fields_ = [
        ("common", Common),
        ("chunk_digest", ctypes.c_uint64),
        ("valid_until_ns", ctypes.c_uint64),
        ("chunk_len", ctypes.c_uint32),
        ("action_dim", ctypes.c_uint32),
        ("exec_horizon", ctypes.c_uint32),
        ("stage", ctypes.c_uint32),
        ("produced_by", ctypes.c_uint32),
        ("purified", ctypes.c_uint32),
        ("control_period_ns", ctypes.c_uint64),
        ("flags", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::CommandHeader/v4"


class StageRecord(ctypes.Structure):
    """One stage of a decision's trail."""

    _fields_ = [
        ("stage", ctypes.c_uint32),
        ("outcome", ctypes.c_uint32),
        ("elapsed_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::StageRecord/v4"


class DecisionHeader(ctypes.Structure):
    """Header of `decision`: the router's record of one step. No payload."""

    _fields_ = [
        ("common", Common),
        ("chunk_digest", ctypes.c_uint64),
        ("decision", ctypes.c_uint32),
        ("verdict", ctypes.c_uint32),
        ("triggered", ctypes.c_uint32),
        ("reasons", ctypes.c_uint32),
        ("violations", ctypes.c_uint32),
        ("shadow", ctypes.c_uint32),
        ("would_have", ctypes.c_uint32),
        ("n_stages", ctypes.c_uint32),
        ("stages", (StageRecord * 8)),
        ("cost_model", ctypes.c_double),
        ("cost_measured_ns", ctypes.c_uint64),
        ("cumulative_cost_model", ctypes.c_double),
        ("cumulative_steps", ctypes.c_uint64),
        ("cumulative_triggers", ctypes.c_uint64),
        ("latched", ctypes.c_uint32),
        ("alert", ctypes.c_uint32),
        ("expected_cost", ctypes.c_double),
        ("always_on_cost", ctypes.c_double),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::DecisionHeader/v4"


class RerunHeader(ctypes.Structure):
    """Header of `rerun`: re-run step `step` as attempt `attempt`. No payload."""

    _fields_ = [
        ("common", Common),
        ("observation", ctypes.c_uint32),
        ("sampling", ctypes.c_uint32),
        ("temperature", ctypes.c_float),
        ("reserved", ctypes.c_uint32),
        ("seed", ctypes.c_uint64),
        ("deadline_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::RerunHeader/v4"


class StatsHeader(ctypes.Structure):
    """Header of `stats`. Payload: `n_histograms` records, each a u32 stage id, a u32 byte length and that many bytes of a serialized HdrHistogram (V2 format)."""

    _fields_ = [
        ("common", Common),
        ("process", ctypes.c_uint32),
        ("n_histograms", ctypes.c_uint32),
        ("interval_start_ns", ctypes.c_uint64),
        ("interval_end_ns", ctypes.c_uint64),
        ("counters", (ctypes.c_uint64 * 16)),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::StatsHeader/v4"


class TruthHeader(ctypes.Structure):
    """Header of `truth`: the simulator's ground truth. No monitor reads it. No payload."""

    _fields_ = [
        ("common", Common),
        ("failure_mode", ctypes.c_uint32),
        ("phase", ctypes.c_uint32),
        ("target_object", ctypes.c_uint32),
        ("attended_object", ctypes.c_uint32),
        ("attention_layer", ctypes.c_uint32),
        ("attention_head", ctypes.c_uint32),
        ("target", (ctypes.c_float * 3)),
        ("intent", (ctypes.c_float * 3)),
        ("cause", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::TruthHeader/v4"


class TraceHeader(ctypes.Structure):
    """Header of `trace` (later): a predicted 2D trace. Payload: L × 2 f32 normalised image coordinates (u, v in [0, 1])."""

    _fields_ = [
        ("common", Common),
        ("length", ctypes.c_uint32),
        ("camera", ctypes.c_uint32),
        ("image_width", ctypes.c_uint32),
        ("image_height", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::TraceHeader/v4"


class PayloadBlock(ctypes.Structure):
    """One 64-byte block of a payload slice; open services with payload_alignment(PAYLOAD_ALIGNMENT)."""

    _fields_ = [("bytes", (ctypes.c_uint8 * 64))]

    @staticmethod
    def type_name() -> str:
        """iceoryx2 type name, identical to the Rust side."""
        return "vigil::PayloadBlock/v4"


@dataclass(frozen=True)
class Qos:
    """Quality of service of a signal; both sides must agree."""

    max_publishers: int
    max_subscribers: int
    max_nodes: int
    history_size: int
    subscriber_max_buffer_size: int
    subscriber_max_borrowed_samples: int
    max_loaned_samples: int
    max_listeners: int


@dataclass(frozen=True)
class SignalSpec:
    """One service of the contract."""

    name: str
    header: type
    shared: bool
    layered: bool
    qos: Qos


SIGNALS = {
    "hidden": SignalSpec("hidden", HiddenHeader, False, True, Qos(1, 4, 8, 0, 8, 2, 2, 4)),
    "k_vis": SignalSpec("k_vis", KVisHeader, False, True, Qos(1, 4, 8, 0, 8, 2, 2, 4)),
    "q_act": SignalSpec("q_act", QActHeader, False, True, Qos(1, 4, 8, 0, 8, 2, 2, 4)),
    "action": SignalSpec("action", ActionHeader, False, False, Qos(1, 8, 12, 0, 32, 2, 2, 8)),
    "context": SignalSpec("context", ContextHeader, False, False, Qos(1, 8, 12, 1, 32, 2, 2, 8)),
    "robot_state": SignalSpec("robot_state", RobotStateHeader, True, False, Qos(1, 8, 12, 0, 256, 2, 2, 8)),
    "episode": SignalSpec("episode", EpisodeHeader, True, False, Qos(1, 8, 12, 1, 32, 2, 2, 8)),
    "operator": SignalSpec("operator", OperatorHeader, True, False, Qos(1, 8, 12, 0, 32, 2, 2, 8)),
    "monitor": SignalSpec("monitor", MonitorHeader, False, False, Qos(1, 8, 12, 0, 32, 2, 2, 8)),
    "attention_map": SignalSpec("attention_map", AttentionMapHeader, False, False, Qos(1, 8, 12, 0, 32, 2, 2, 8)),
    "command": SignalSpec("command", CommandHeader, True, False, Qos(1, 8, 12, 0, 32, 2, 2, 8)),
    "decision": SignalSpec("decision", DecisionHeader, True, False, Qos(1, 8, 12, 0, 32, 2, 2, 8)),
    "rerun": SignalSpec("rerun", RerunHeader, False, False, Qos(1, 8, 12, 0, 32, 2, 2, 8)),
    "stats": SignalSpec("stats", StatsHeader, True, False, Qos(8, 8, 12, 0, 32, 2, 2, 8)),
    "truth": SignalSpec("truth", TruthHeader, False, False, Qos(1, 8, 12, 0, 32, 2, 2, 8)),
    "trace": SignalSpec("trace", TraceHeader, False, False, Qos(1, 8, 12, 0, 32, 2, 2, 8)),
}
