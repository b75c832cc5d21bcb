//! Headers of the frames vigil's own processes and the robot side publish: `robot_state`,
//! `episode`, `operator` (from outside the VLA), `monitor`, `attention_map` (sidecar),
//! `command`, `decision`, `rerun` (router), `stats` (every process), `truth` (simulator),
//! `trace` (later). All carry `model_id` 0.

use iceoryx2::prelude::ZeroCopySend;

use crate::contract;
use crate::vla::{Common, Pose};

/// Most joints `robot_state` carries.
pub const MAX_JOINTS: usize = 16;
/// Most stages a `decision` trail records.
pub const MAX_STAGES: usize = 8;
/// Counters in a `stats` frame, indexed by `Counter`.
pub const N_COUNTERS: usize = 16;

contract! {
    /// Header of `robot_state`, from the robot controller at its own rate. No payload.
    #[type_name = "vigil::RobotStateHeader/v4", size = 376, align = 8]
    pub struct RobotStateHeader {
        /// Common block; episode/step/attempt are 0, `t_capture_ns` is the state's time.
        pub common: Common,
        /// Controller's own timestamp of the state, CLOCK_MONOTONIC ns.
        pub t_state_ns: u64,
        /// End-effector (tool-centre-point) pose T_base←ee.
        pub ee_pose: Pose,
        /// Gripper opening, metres between fingers.
        pub gripper: f32,
        /// 1 when the controller reports the gripper closed.
        pub gripper_closed: u32,
        /// Valid entries of the joint arrays.
        pub n_joints: u32,
        /// Joint positions, rad (or m for prismatic joints).
        pub joint_positions: [f32; 16],
        /// Joint velocities, rad/s (or m/s).
        pub joint_velocities: [f32; 16],
        /// Valid entries of the wrist-camera arrays.
        pub n_wrist: u32,
        /// Zero.
        pub reserved: u32,
        /// Camera index of each wrist camera.
        pub wrist_camera_index: [u32; 4],
        /// T_base←cam of each wrist camera at `t_state_ns`.
        pub wrist_poses: [Pose; 4],
    }
}

contract! {
    /// Header of `episode`, from the operator/task system. No payload.
    #[type_name = "vigil::EpisodeHeader/v4", size = 96, align = 8]
    pub struct EpisodeHeader {
        /// Common block; `episode` is the episode this frame starts or ends.
        pub common: Common,
        /// `EpisodeEvent` code.
        pub event: u32,
        /// `Outcome` code (`not_applicable` on start).
        pub outcome: u32,
        /// `Judge` code (`not_applicable` on start).
        pub judged_by: u32,
        /// Task id (seen/unseen splits are made over it).
        pub task_id: u32,
        /// Authorised instruction id.
        pub instruction_id: u64,
        /// xxh3-64 of the instruction's UTF-8 text.
        pub instruction_hash: u64,
    }
}

contract! {
    /// Header of `operator`. No payload.
    #[type_name = "vigil::OperatorHeader/v4", size = 72, align = 8]
    pub struct OperatorHeader {
        /// Common block.
        pub common: Common,
        /// `OperatorCommand` code.
        pub command: u32,
        /// Operator id.
        pub operator_id: u32,
    }
}

contract! {
    /// Header of `monitor`: the sidecar's result for one attempt. No payload.
    #[type_name = "vigil::MonitorHeader/v4", size = 184, align = 8]
    pub struct MonitorHeader {
        /// Common block of the attempt judged.
        pub common: Common,
        /// Chunk digest of the action chunk judged.
        pub chunk_digest: u64,
        /// Version of the thresholds in force.
        pub thresholds_version: u64,
        /// Probe distance d_t, metres; +∞ when moving away.
        pub d_t: f32,
        /// Attention mass c_t on the target region.
        pub c_t: f32,
        /// Lift c_t · n_vis / |Ω|.
        pub lift: f32,
        /// Share of full-row attention mass on visual keys (needs log-sum-exp).
        pub vision_share: f32,
        /// SAFE score s_t.
        pub safe_score: f32,
        /// Entropy of M_t, nats.
        pub attn_entropy: f32,
        /// Probe's target p̂ in the base frame, metres.
        pub p_hat: [f32; 3],
        /// `Phase` code the distance was measured in.
        pub phase: u32,
        /// `Validity` bits.
        pub valid: u32,
        /// `Trigger` bits.
        pub triggers: u32,
        /// `Reason` bits.
        pub reasons: u32,
        /// 1 when the SAFE alarm is latched.
        pub safe_alarm: u32,
        /// Camera index of the peak patch.
        pub peak_camera: u32,
        /// Peak patch row.
        pub peak_row: u32,
        /// Peak patch column.
        pub peak_col: u32,
        /// Attempt whose features the SAFE head consumed.
        pub features_attempt: u32,
        /// Compute time of probe, attention, SAFE and the whole step, ns.
        pub compute_ns: [u64; 4],
    }
}

contract! {
    /// One camera's grid in an `attention_map` payload.
    #[type_name = "vigil::MapCamera/v4", size = 32, align = 8]
    pub struct MapCamera {
        /// Camera index.
        pub camera_index: u32,
        /// Grid rows.
        pub rows: u32,
        /// Grid columns.
        pub cols: u32,
        /// Zero.
        pub reserved: u32,
        /// Byte offset of this camera's f32 grid (row-major).
        pub offset: u64,
        /// Byte length of the grid.
        pub bytes: u64,
    }
}

contract! {
    /// Header of `attention_map`: M_t per camera. Payload: f32 grids as the table says.
    #[type_name = "vigil::AttentionMapHeader/v4", size = 208, align = 8]
    pub struct AttentionMapHeader {
        /// Common block of the attempt.
        pub common: Common,
        /// Layer used.
        pub layer: u32,
        /// Head used; 0xFFFFFFFF = mean over heads.
        pub head: u32,
        /// Valid entries of `cameras`.
        pub n_cameras: u32,
        /// Zero.
        pub reserved: u32,
        /// Camera table.
        pub cameras: [MapCamera; 4],
    }
}

contract! {
    /// Header of `command`: an approved chunk. Payload: H × d_a f32 in decoded metric units
    /// (translation m, rotation rad as the context's representation, gripper as decoded).
    #[type_name = "vigil::CommandHeader/v4", size = 120, align = 8]
    pub struct CommandHeader {
        /// Common block of the step (source = producer).
        pub common: Common,
        /// Digest of the chunk this command came from.
        pub chunk_digest: u64,
        /// The controller must not execute this command after this CLOCK_MONOTONIC ns.
        pub valid_until_ns: u64,
        /// Rows H.
        pub chunk_len: u32,
        /// Dims d_a.
        pub action_dim: u32,
        /// Rows to execute.
        pub exec_horizon: u32,
        /// `Stage` code that produced it.
        pub stage: u32,
        /// `Source` code of the model (or `none` for the control fallback).
        pub produced_by: u32,
        /// `Purified` bits.
        pub purified: u32,
        /// Control period of one row, ns.
        pub control_period_ns: u64,
        /// `CommandFlags` bits.
        pub flags: u32,
        /// Zero.
        pub reserved: u32,
    }
}

contract! {
    /// One stage of a decision's trail.
    #[type_name = "vigil::StageRecord/v4", size = 16, align = 8]
    pub struct StageRecord {
        /// `Stage` code.
        pub stage: u32,
        /// `StageOutcome` code.
        pub outcome: u32,
        /// Time spent in the stage, ns.
        pub elapsed_ns: u64,
    }
}

contract! {
    /// Header of `decision`: the router's record of one step. No payload.
    #[type_name = "vigil::DecisionHeader/v4", size = 296, align = 8]
    pub struct DecisionHeader {
        /// Common block of the step (attempt = the attempt decided on).
        pub common: Common,
        /// Digest of the chunk decided on.
        pub chunk_digest: u64,
        /// `Decision` code.
        pub decision: u32,
        /// `Verdict` code.
        pub verdict: u32,
        /// r_t: 1 when the step triggered.
        pub triggered: u32,
        /// `Reason` bits.
        pub reasons: u32,
        /// `Violation` bits.
        pub violations: u32,
        /// 1 in shadow mode (the chunk was approved unchanged).
        pub shadow: u32,
        /// `Decision` code the router would have taken (shadow mode), else equal to `decision`.
        pub would_have: u32,
        /// Valid entries of `stages`.
        pub n_stages: u32,
        /// Stage trail.
        pub stages: [StageRecord; 8],
        /// Modelled cost of this step, in VLA forward passes.
        pub cost_model: f64,
        /// Measured time of the purification stages, ns.
        pub cost_measured_ns: u64,
        /// Running modelled cost of the episode.
        pub cumulative_cost_model: f64,
        /// Steps decided so far in the run.
        pub cumulative_steps: u64,
        /// Triggered steps so far in the run.
        pub cumulative_triggers: u64,
        /// `LatchCode`: why a stop is latched at this step (`none`: not latched). A `refuse`
        /// with `none` is a step-level safe stop (out of time), not latched.
        pub latched: u32,
        /// `AlertCode` raised at this step.
        pub alert: u32,
        /// The running E[C] of the hierarchy: expected cost of one step in VLA forward passes
        /// (docs/ROUTER.md) from the estimates so far.
        pub expected_cost: f64,
        /// The running E[C] of always-on purification, for the saving 1 − E[C] / this.
        pub always_on_cost: f64,
    }
}

contract! {
    /// Header of `rerun`: re-run step `step` as attempt `attempt`. No payload.
    #[type_name = "vigil::RerunHeader/v4", size = 96, align = 8]
    pub struct RerunHeader {
        /// Common block: the step to re-run and the attempt number to give it.
        pub common: Common,
        /// `ObservationMode` code.
        pub observation: u32,
        /// `Sampling` code.
        pub sampling: u32,
        /// Sampling temperature.
        pub temperature: f32,
        /// Zero.
        pub reserved: u32,
        /// Sampling seed.
        pub seed: u64,
        /// The answer is useless after this CLOCK_MONOTONIC ns.
        pub deadline_ns: u64,
    }
}

contract! {
    /// Header of `stats`. Payload: `n_histograms` records, each a u32 stage id, a u32 byte
    /// length and that many bytes of a serialized HdrHistogram (V2 format).
    #[type_name = "vigil::StatsHeader/v4", size = 216, align = 8]
    pub struct StatsHeader {
        /// Common block.
        pub common: Common,
        /// `ProcessKind` code.
        pub process: u32,
        /// Histogram records in the payload.
        pub n_histograms: u32,
        /// Start of the interval, CLOCK_MONOTONIC ns.
        pub interval_start_ns: u64,
        /// End of the interval.
        pub interval_end_ns: u64,
        /// Counters since start, indexed by `Counter`.
        pub counters: [u64; 16],
    }
}

contract! {
    /// Header of `truth`: the simulator's ground truth. No monitor reads it. No payload.
    #[type_name = "vigil::TruthHeader/v4", size = 120, align = 8]
    pub struct TruthHeader {
        /// Common block of the step.
        pub common: Common,
        /// `FailureMode` code.
        pub failure_mode: u32,
        /// `Phase` code.
        pub phase: u32,
        /// Id of the task's target object.
        pub target_object: u32,
        /// Id of the object the policy attends to.
        pub attended_object: u32,
        /// Layer in which attention is informative.
        pub attention_layer: u32,
        /// Head in which attention is informative.
        pub attention_head: u32,
        /// True grasp target, base frame, metres.
        pub target: [f32; 3],
        /// The policy's intended endpoint, base frame, metres.
        pub intent: [f32; 3],
        /// `Cause` code: the episode's outcome and its cause once this attempt's executed rows
        /// have run (`running` until the episode ends).
        pub cause: u32,
        /// Zero.
        pub reserved: u32,
    }
}

contract! {
    /// Header of `trace` (later): a predicted 2D trace. Payload: L × 2 f32 normalised image
    /// coordinates (u, v in [0, 1]).
    #[type_name = "vigil::TraceHeader/v4", size = 80, align = 8]
    pub struct TraceHeader {
        /// Common block.
        pub common: Common,
        /// Waypoints L.
        pub length: u32,
        /// Camera index.
        pub camera: u32,
        /// Image width, pixels.
        pub image_width: u32,
        /// Image height, pixels.
        pub image_height: u32,
    }
}
