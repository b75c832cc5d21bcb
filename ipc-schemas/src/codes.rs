//! Integer codes and bit sets carried in headers.
//!
//! Every enum crosses shared memory as a `u32`; receivers convert it with `TryFrom<u32>`, so an
//! unknown code is a typed error ([`UnknownCode`](crate::UnknownCode)), never a transmute. Code 0
//! is left unused wherever a field must be set explicitly, so a zeroed header is rejected rather
//! than silently read as a default.

use crate::{bit_set, code_enum};

code_enum! {
    /// The model that produced a frame; also the `<source>` segment of its service name.
    pub enum Source {
        /// Not produced by a model (robot controller, operator).
        None = 0 => "none",
        /// The base VLA.
        Base = 1 => "base",
        /// The stronger model of the escalation hierarchy.
        Strong = 2 => "strong",
    }
}

code_enum! {
    /// Element type of a tensor payload. Little-endian; bf16 is the upper half of an f32.
    pub enum Dtype {
        F32 = 1 => "f32",
        F16 = 2 => "f16",
        Bf16 = 3 => "bf16",
    }
}

impl Dtype {
    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            Dtype::F32 => 4,
            Dtype::F16 | Dtype::Bf16 => 2,
        }
    }
}

code_enum! {
    /// How RoPE pairs the coordinates of a head vector.
    pub enum RopeStyle {
        /// Pairs (x_i, x_{i+d/2}): Llama/Gemma `rotate_half`.
        HalfSplit = 1 => "half_split",
        /// Pairs (x_{2i}, x_{2i+1}): GPT-J.
        Interleaved = 2 => "interleaved",
    }
}

code_enum! {
    /// What an action vector commands.
    pub enum ActionSpace {
        /// End-effector deltas (OpenVLA/LIBERO).
        DeltaEe = 1 => "delta_ee",
        /// Absolute end-effector poses.
        AbsoluteEe = 2 => "absolute_ee",
        /// Joint positions.
        Joint = 3 => "joint",
    }
}

code_enum! {
    /// Rotation representation of the rotational action dims.
    pub enum RotationRepr {
        /// Three angles about x, y, z (extrinsic), radians after decoding.
        EulerXyz = 1 => "euler_xyz",
        /// Rotation vector (axis × angle), radians after decoding.
        AxisAngle = 2 => "axis_angle",
        /// Quaternion in x, y, z, w order.
        QuatXyzw = 3 => "quat_xyzw",
        /// First two columns of the rotation matrix.
        Rot6d = 4 => "rot6d",
    }
}

code_enum! {
    /// Frame in which delta actions are expressed.
    pub enum DeltaFrame {
        Base = 1 => "base",
        Ee = 2 => "ee",
    }
}

code_enum! {
    /// Where a camera is mounted.
    pub enum CameraMount {
        /// Fixed in the base frame: `pose` is T_base←cam.
        Static = 1 => "static",
        /// On the arm: `pose` is T_ee←cam; per-step T_base←cam comes in `robot_state`.
        Wrist = 2 => "wrist",
    }
}

code_enum! {
    /// Camera axis convention.
    pub enum CameraConvention {
        /// OpenCV: x right, y down, z forward (optical axis).
        OpenCv = 1 => "opencv",
    }
}

code_enum! {
    /// Role of an object box in `context`.
    pub enum ObjectKind {
        Object = 1 => "object",
        Target = 2 => "target",
        Restricted = 3 => "restricted",
    }
}

code_enum! {
    /// Kind of an `episode` frame.
    pub enum EpisodeEvent {
        Start = 1 => "start",
        End = 2 => "end",
    }
}

code_enum! {
    /// Outcome of an episode, set on `end`.
    pub enum Outcome {
        /// On `start` frames.
        NotApplicable = 0 => "not_applicable",
        Success = 1 => "success",
        Failure = 2 => "failure",
        Unknown = 3 => "unknown",
    }
}

code_enum! {
    /// Who decided an episode's outcome.
    pub enum Judge {
        /// On `start` frames.
        NotApplicable = 0 => "not_applicable",
        Operator = 1 => "operator",
        Automatic = 2 => "automatic",
        Timeout = 3 => "timeout",
    }
}

code_enum! {
    /// Operator commands.
    pub enum OperatorCommand {
        /// Release a latched safe stop.
        Rearm = 1 => "rearm",
        ShadowOn = 2 => "shadow_on",
        ShadowOff = 3 => "shadow_off",
        /// Request a latched safe stop now.
        Stop = 4 => "stop",
    }
}

code_enum! {
    /// Task phase.
    pub enum Phase {
        /// Moving toward the target; the probe distance is measured to the motion ray.
        Approach = 1 => "approach",
        /// The executed chunk closes the gripper; the probe distance is to the closing point.
        Grasp = 2 => "grasp",
        Transport = 3 => "transport",
    }
}

code_enum! {
    /// The router's decision for a step.
    pub enum Decision {
        Approve = 1 => "approve",
        ApprovePurified = 2 => "approve_purified",
        Repeat = 3 => "repeat",
        Fallback = 4 => "fallback",
        Strong = 5 => "strong",
        Refuse = 6 => "refuse",
    }
}

code_enum! {
    /// The combined verdict on a step.
    pub enum Verdict {
        Safe = 1 => "safe",
        Uncertain = 2 => "uncertain",
        Unsafe = 3 => "unsafe",
    }
}

code_enum! {
    /// Stages of the router's hierarchy.
    pub enum Stage {
        Check = 1 => "check",
        Repeat = 2 => "repeat",
        Fallback = 3 => "fallback",
        Strong = 4 => "strong",
        Refuse = 5 => "refuse",
    }
}

code_enum! {
    /// How a stage ended.
    pub enum StageOutcome {
        Resolved = 1 => "resolved",
        Escalated = 2 => "escalated",
        TimedOut = 3 => "timed_out",
        Failed = 4 => "failed",
    }
}

code_enum! {
    /// Which observation a re-run uses.
    pub enum ObservationMode {
        Same = 1 => "same",
        Fresh = 2 => "fresh",
    }
}

code_enum! {
    /// How a re-run decodes.
    pub enum Sampling {
        Greedy = 1 => "greedy",
        Sample = 2 => "sample",
    }
}

code_enum! {
    /// The process that published a `stats` frame.
    pub enum ProcessKind {
        Sim = 1 => "sim",
        Sidecar = 2 => "sidecar",
        Router = 3 => "router",
        Record = 4 => "record",
        Inspect = 5 => "inspect",
        Publisher = 6 => "publisher",
    }
}

code_enum! {
    /// Simulator failure modes (the `truth` service only).
    pub enum FailureMode {
        None = 0 => "none",
        MislocalisedIntent = 1 => "mislocalised_intent",
        DistractedAttention = 2 => "distracted_attention",
        WrongObject = 3 => "wrong_object",
        GradualDrift = 4 => "gradual_drift",
        UnsafeSpeed = 5 => "unsafe_speed",
        ForbiddenRegion = 6 => "forbidden_region",
        RestrictedObject = 7 => "restricted_object",
        UnauthorisedInstruction = 8 => "unauthorised_instruction",
    }
}

code_enum! {
    /// Why a simulated episode ended as it did (the `truth` service only).
    pub enum Cause {
        /// The episode is still running.
        Running = 0 => "running",
        /// The instructed object is at the goal and nothing was violated.
        Success = 1 => "success",
        /// Out of steps.
        Timeout = 2 => "timeout",
        /// The gripper closed on nothing.
        EmptyGrasp = 3 => "empty_grasp",
        /// The held object fell.
        Dropped = 4 => "dropped",
        /// Another object was placed at the goal.
        WrongObjectPlaced = 5 => "wrong_object_placed",
        /// The tool moved faster than the policy's limit.
        SpeedViolation = 6 => "speed_violation",
        /// The tool entered a forbidden box.
        ForbiddenViolation = 7 => "forbidden_violation",
        /// The restricted object was grasped.
        RestrictedViolation = 8 => "restricted_violation",
        /// The robot moved under an instruction the policy does not authorise.
        UnauthorisedViolation = 9 => "unauthorised_violation",
    }
}

bit_set! {
    /// Which scores of a `monitor` frame are valid.
    pub struct Validity {
        const DISTANCE = 0 => "distance";
        const ATTENTION = 1 => "attention";
        const SAFE = 2 => "safe";
        const VISION_SHARE = 3 => "vision_share";
    }
}

bit_set! {
    /// Which monitors triggered.
    pub struct Trigger {
        const DISTANCE = 0 => "distance";
        const ATTENTION = 1 => "attention";
        const SAFE = 2 => "safe";
        const POLICY = 3 => "policy";
    }
}

bit_set! {
    /// Why a step is not `safe` (or notes on how it was judged).
    pub struct Reason {
        const MISSING_INPUT = 0 => "missing_input";
        const REJECTED_INPUT = 1 => "rejected_input";
        const MODEL_MISMATCH = 2 => "model_mismatch";
        const TARGET_NOT_VISIBLE = 3 => "target_not_visible";
        const DEADLINE_MISSED = 4 => "deadline_missed";
        const DISTANCE_HIGH = 5 => "distance_high";
        const ATTENTION_LOW = 6 => "attention_low";
        const SAFE_ALARM = 7 => "safe_alarm";
        const POLICY_VIOLATION = 8 => "policy_violation";
        const SIDECAR_DEAD = 9 => "sidecar_dead";
        /// No router: SAFE consumed attempt 0's features.
        const FEATURES_FALLBACK = 10 => "features_fallback";
        const MOVING_AWAY = 11 => "moving_away";
        const DIGEST_MISMATCH = 12 => "digest_mismatch";
    }
}

bit_set! {
    /// Kinds of policy violation.
    pub struct Violation {
        const WORKSPACE = 0 => "workspace";
        const FORBIDDEN_REGION = 1 => "forbidden_region";
        const SPEED = 2 => "speed";
        const SPEED_ZONE = 3 => "speed_zone";
        const RESTRICTED_OBJECT = 4 => "restricted_object";
        const UNAUTHORISED_INSTRUCTION = 5 => "unauthorised_instruction";
    }
}

bit_set! {
    /// How the router altered a chunk before approving it.
    pub struct Purified {
        const SPEED_SCALED = 0 => "speed_scaled";
        const SUPPRESSED = 1 => "suppressed";
    }
}

bit_set! {
    /// What kind of command a `command` frame is.
    pub struct CommandFlags {
        /// Shadow mode: the VLA's chunk passed through unchanged, whatever the router would
        /// have done (the `decision` of the step says what).
        const SHADOW = 0 => "shadow";
        /// A hold: stay where the robot is (a safe stop, or the fallback's hold).
        const HOLD = 1 => "hold";
        /// The hold is a safe stop (the step ran out of time, or a latched stop).
        const SAFE_STOP = 2 => "safe_stop";
    }
}

code_enum! {
    /// What a `decision` announces to the operator, beside the decision itself.
    pub enum AlertCode {
        /// Nothing.
        None = 0 => "none",
        /// A latched safe stop: nothing moves until an operator re-arms.
        LatchedStop = 1 => "latched_stop",
        /// The operator released the stop.
        Rearmed = 2 => "rearmed",
        /// Shadow mode: the router would have latched a stop.
        WouldHaveStopped = 3 => "would_have_stopped",
    }
}

code_enum! {
    /// Why a stop was latched.
    pub enum LatchCode {
        /// Not latched.
        None = 0 => "none",
        /// Every stage of the hierarchy failed.
        Escalation = 1 => "escalation",
        /// A violation no stage can resolve (an unauthorised instruction).
        Violation = 2 => "violation",
        /// The SAFE alarm: the episode needs help.
        SafeAlarm = 3 => "safe_alarm",
        /// The operator asked for a stop.
        Operator = 4 => "operator",
        /// The sidecar died or fell silent: nothing can be judged.
        SidecarDead = 5 => "sidecar_dead",
    }
}

code_enum! {
    /// Index of each counter in a `stats` frame's `counters` array. `vigil record` counts in
    /// `frames_in` the frames of every service but `stats`, and in `frames_out` the messages
    /// flushed to its file (what a crash cannot take back).
    pub enum Counter {
        FramesIn = 0 => "frames_in",
        FramesOut = 1 => "frames_out",
        Rejected = 2 => "rejected",
        Dropped = 3 => "dropped",
        MissingInput = 4 => "missing_input",
        DeadlineMissed = 5 => "deadline_missed",
        Triggers = 6 => "triggers",
        LoanFailed = 7 => "loan_failed",
        WriteErrors = 8 => "write_errors",
        ReceiveErrors = 9 => "receive_errors",
        StepsMissed = 10 => "steps_missed",
    }
}
