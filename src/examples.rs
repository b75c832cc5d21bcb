//! Small, valid, deterministic example frames for every signal, and ways to break them.
//!
//! `vigil ipc send --example` publishes these so a user can smoke-test a deployment, and the
//! tests use them to round-trip every service and to check that each kind of malformed frame
//! is rejected with its reason. Values come from a seeded xorshift generator, so the same seed
//! gives the same bytes.

use bytemuck::bytes_of;
use ipc_schemas::hash::model_id;
use ipc_schemas::*;

use crate::sim::profile::libero_decoding;

/// The checkpoint string example VLA frames hash into their `model_id`.
pub const EXAMPLE_CHECKPOINT: &str = "example-vla";
/// The layer of example layered signals.
pub const EXAMPLE_LAYER: u32 = 8;
/// The pooling string of example frames.
pub const EXAMPLE_POOLING: &str = "mean";

/// `model_id` of the example frames.
pub fn example_model_id() -> u64 {
    model_id(EXAMPLE_CHECKPOINT, EXAMPLE_LAYER, EXAMPLE_POOLING)
}

/// A frame as raw bytes: header and payload.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RawFrame {
    pub signal: Signal,
    pub header: Vec<u8>,
    pub payload: Vec<u8>,
}

impl RawFrame {
    /// Replaces the payload and states its length in the header's `payload_len`, as a
    /// publishing port would.
    pub fn set_payload(&mut self, payload: Vec<u8>) {
        let n = core::mem::size_of::<Common>();
        if let Some(bytes) = self.header.get_mut(..n) {
            let mut c: Common = bytemuck::pod_read_unaligned(bytes);
            c.payload_len = payload.len() as u64;
            bytes.copy_from_slice(bytes_of(&c));
        }
        self.payload = payload;
    }
}

/// Ways to break a frame, each caught by validation with its own reason.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Corruption {
    /// Payload one element shorter than the header implies.
    ShortPayload,
    /// A dim set to zero.
    ZeroDim,
    /// A dim above the configured limits.
    OversizedDim,
    /// An enum code no variant has.
    UnknownCode,
    /// Another schema version.
    WrongVersion,
    /// Another `model_id`.
    WrongModel,
    /// A NaN in the tensor.
    Nan,
    /// An infinity in the tensor.
    Inf,
    /// `Common::payload_len` one block longer than the payload sent.
    LyingLength,
}

impl Corruption {
    /// Every corruption.
    pub const ALL: [Corruption; 9] = [
        Corruption::ShortPayload,
        Corruption::ZeroDim,
        Corruption::OversizedDim,
        Corruption::UnknownCode,
        Corruption::WrongVersion,
        Corruption::WrongModel,
        Corruption::Nan,
        Corruption::Inf,
        Corruption::LyingLength,
    ];

    /// The `FrameError::kind` validation reports for this corruption.
    pub fn expected_kind(self) -> &'static str {
        match self {
            Corruption::ShortPayload | Corruption::LyingLength => "payload_length",
            Corruption::ZeroDim => "zero_dim",
            Corruption::OversizedDim => "above_limit",
            Corruption::UnknownCode => "unknown_code",
            Corruption::WrongVersion => "schema_version",
            Corruption::WrongModel => "model_mismatch",
            Corruption::Nan | Corruption::Inf => "non_finite",
        }
    }
}

impl crate::Named for Corruption {
    const ALL: &'static [Corruption] = &Corruption::ALL;
    fn name(self) -> &'static str {
        match self {
            Corruption::ShortPayload => "short-payload",
            Corruption::ZeroDim => "zero-dim",
            Corruption::OversizedDim => "oversized-dim",
            Corruption::UnknownCode => "unknown-code",
            Corruption::WrongVersion => "wrong-version",
            Corruption::WrongModel => "wrong-model",
            Corruption::Nan => "nan",
            Corruption::Inf => "inf",
            Corruption::LyingLength => "lying-length",
        }
    }
}

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    /// Uniform in [-1, 1).
    fn f(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
    fn floats(&mut self, n: usize) -> Vec<u8> {
        (0..n).flat_map(|_| self.f().to_le_bytes()).collect()
    }
}

fn ident() -> Pose {
    Pose {
        position: [0.0; 3],
        quat_xyzw: [0.0, 0.0, 0.0, 1.0],
    }
}

fn common(source: Source, seed: u64, vla: bool) -> Common {
    let mut c = Common::new(source, 7, seed, 0);
    c.t_capture_ns = 1_000_000 + seed;
    c.t_publish_ns = 2_000_000 + seed;
    if vla {
        c.model_id = example_model_id();
    }
    c
}

/// A frame whose `payload_len` states its payload, as a publishing port would stamp it.
fn frame<H: SignalHeader>(h: &H, payload: Vec<u8>) -> RawFrame {
    let mut h = *h;
    h.common_mut().payload_len = payload.len() as u64;
    RawFrame {
        signal: H::SIGNAL,
        header: bytes_of(&h).to_vec(),
        payload,
    }
}

/// A valid example frame of `signal` for `source` (ignored by robot-wide signals).
pub fn example(signal: Signal, source: Source, seed: u64) -> RawFrame {
    let mut rng = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let none = Source::None;
    match signal {
        Signal::Hidden => {
            let h = HiddenHeader {
                common: common(source, seed, true),
                layer: EXAMPLE_LAYER,
                dtype: Dtype::F32.into(),
                n_tokens: 4,
                dim: 8,
                visual: TokenRange { start: 0, end: 2 },
                text: TokenRange { start: 2, end: 3 },
                action: TokenRange { start: 3, end: 4 },
                ..Default::default()
            };
            frame(&h, rng.floats(32))
        }
        Signal::KVis => {
            let (heads, hd, n_vis) = (2u32, 4u32, 6u32);
            let k_bytes = u64::from(n_vis * heads * hd * 4);
            let mut cameras = [CameraTokens::default(); 4];
            cameras[0] = CameraTokens {
                camera_index: 0,
                first_vis: 0,
                grid_rows: 2,
                grid_cols: 2,
            };
            cameras[1] = CameraTokens {
                camera_index: 1,
                first_vis: 4,
                grid_rows: 1,
                grid_cols: 2,
            };
            let h = KVisHeader {
                common: common(source, seed, true),
                layer: EXAMPLE_LAYER,
                dtype: Dtype::F32.into(),
                n_kv_heads: heads,
                head_dim: hd,
                n_vis,
                n_cameras: 2,
                rope_style: RopeStyle::HalfSplit.into(),
                rope_base: 10_000.0,
                cameras,
                k_offset: 0,
                k_bytes,
                pos_offset: k_bytes,
                pos_bytes: u64::from(n_vis * 4),
                ..Default::default()
            };
            let mut p = rng.floats((k_bytes / 4) as usize);
            p.extend((1..=n_vis as i32).flat_map(i32::to_le_bytes));
            frame(&h, p)
        }
        Signal::QAct => {
            let (heads, hd, n_act) = (4u32, 4u32, 3u32);
            let q_bytes = u64::from(n_act * heads * hd * 4);
            let pos_bytes = u64::from(n_act * 4);
            let h = QActHeader {
                common: common(source, seed, true),
                layer: EXAMPLE_LAYER,
                dtype: Dtype::F32.into(),
                n_heads: heads,
                head_dim: hd,
                n_act,
                rope_style: RopeStyle::HalfSplit.into(),
                rope_base: 10_000.0,
                softmax_scale: 0.5,
                lse_present: 1,
                q_offset: 0,
                q_bytes,
                pos_offset: q_bytes,
                pos_bytes,
                lse_offset: q_bytes + pos_bytes,
                lse_bytes: u64::from(n_act * heads * 4),
                ..Default::default()
            };
            let mut p = rng.floats((q_bytes / 4) as usize);
            p.extend((10..10 + n_act as i32).flat_map(i32::to_le_bytes));
            p.extend(rng.floats((n_act * heads) as usize));
            frame(&h, p)
        }
        Signal::Action => {
            let n = 4 * 7 * 4;
            let h = ActionHeader {
                common: common(source, seed, true),
                chunk_len: 4,
                exec_horizon: 2,
                action_dim: 7,
                action_space: ActionSpace::DeltaEe.into(),
                dtype: Dtype::F32.into(),
                entropy_present: 1,
                control_period_ns: 50_000_000,
                actions_offset: 0,
                actions_bytes: n,
                entropy_offset: n,
                entropy_bytes: n,
            };
            frame(&h, rng.floats(2 * 4 * 7))
        }
        Signal::Context => example_context(source, seed),
        Signal::RobotState => {
            let mut h = RobotStateHeader {
                common: common(none, 0, false),
                t_state_ns: 3_000_000 + seed,
                ee_pose: Pose {
                    position: [0.4, 0.0, 0.3],
                    quat_xyzw: [0.0, 1.0, 0.0, 0.0],
                },
                gripper: 0.08,
                n_joints: 7,
                n_wrist: 1,
                ..Default::default()
            };
            for i in 0..7 {
                h.joint_positions[i] = rng.f();
                h.joint_velocities[i] = rng.f() * 0.1;
            }
            h.wrist_camera_index[0] = 1;
            h.wrist_poses[0] = ident();
            frame(&h, Vec::new())
        }
        Signal::Episode => {
            let h = EpisodeHeader {
                common: common(none, 0, false),
                event: EpisodeEvent::Start.into(),
                task_id: 3,
                instruction_id: 42,
                instruction_hash: hash::text_hash("put the bowl on the plate"),
                ..Default::default()
            };
            frame(&h, Vec::new())
        }
        Signal::Operator => {
            let h = OperatorHeader {
                common: common(none, 0, false),
                command: OperatorCommand::Rearm.into(),
                operator_id: 1,
            };
            frame(&h, Vec::new())
        }
        Signal::Monitor => {
            let h = MonitorHeader {
                common: common(source, seed, false),
                chunk_digest: 0x1234_5678_9abc_def0,
                thresholds_version: 1,
                d_t: f32::INFINITY,
                c_t: 0.4,
                lift: 2.5,
                safe_score: 0.1,
                attn_entropy: 3.0,
                p_hat: [0.5, 0.1, 0.05],
                phase: Phase::Approach.into(),
                valid: Validity::DISTANCE | Validity::ATTENTION | Validity::SAFE,
                reasons: Reason::MOVING_AWAY,
                compute_ns: [1000, 2000, 3000, 7000],
                ..Default::default()
            };
            frame(&h, Vec::new())
        }
        Signal::AttentionMap => {
            let mut cameras = [MapCamera::default(); 4];
            cameras[0] = MapCamera {
                camera_index: 0,
                rows: 2,
                cols: 2,
                reserved: 0,
                offset: 0,
                bytes: 16,
            };
            cameras[1] = MapCamera {
                camera_index: 1,
                rows: 1,
                cols: 2,
                reserved: 0,
                offset: 16,
                bytes: 8,
            };
            let h = AttentionMapHeader {
                common: common(source, seed, false),
                layer: EXAMPLE_LAYER,
                head: u32::MAX,
                n_cameras: 2,
                reserved: 0,
                cameras,
            };
            frame(&h, rng.floats(6))
        }
        Signal::Command => {
            let h = CommandHeader {
                common: common(source, seed, false),
                chunk_digest: 0x1234_5678_9abc_def0,
                valid_until_ns: 9_000_000,
                chunk_len: 4,
                action_dim: 7,
                exec_horizon: 2,
                stage: Stage::Check.into(),
                produced_by: source.into(),
                purified: 0,
                control_period_ns: 50_000_000,
                flags: 0,
                reserved: 0,
            };
            frame(&h, rng.floats(28))
        }
        Signal::Decision => {
            let mut h = DecisionHeader {
                common: common(source, seed, false),
                chunk_digest: 0x1234_5678_9abc_def0,
                decision: Decision::Approve.into(),
                verdict: Verdict::Safe.into(),
                would_have: Decision::Approve.into(),
                n_stages: 1,
                cost_model: 1.05,
                cumulative_cost_model: 1.05,
                cumulative_steps: 1,
                expected_cost: 1.1,
                always_on_cost: 2.0,
                ..Default::default()
            };
            h.stages[0] = StageRecord {
                stage: Stage::Check.into(),
                outcome: StageOutcome::Resolved.into(),
                elapsed_ns: 5000,
            };
            frame(&h, Vec::new())
        }
        Signal::Rerun => {
            let mut c = common(source, seed, false);
            c.attempt = 1;
            let h = RerunHeader {
                common: c,
                observation: ObservationMode::Fresh.into(),
                sampling: Sampling::Greedy.into(),
                seed: 99,
                deadline_ns: 8_000_000,
                ..Default::default()
            };
            frame(&h, Vec::new())
        }
        Signal::Stats => {
            let mut h = StatsHeader {
                common: common(none, 0, false),
                process: ProcessKind::Sidecar.into(),
                n_histograms: 1,
                interval_start_ns: 1,
                interval_end_ns: 1_000_000_001,
                ..Default::default()
            };
            h.counters[Counter::FramesIn as usize] = 10;
            let record = [1u32.to_le_bytes(), 4u32.to_le_bytes(), *b"hist"].concat();
            frame(&h, record)
        }
        Signal::Truth => {
            let h = TruthHeader {
                common: common(source, seed, false),
                failure_mode: FailureMode::None.into(),
                phase: Phase::Approach.into(),
                target_object: 1,
                attended_object: 1,
                attention_layer: EXAMPLE_LAYER,
                attention_head: 3,
                target: [0.5, 0.1, 0.05],
                intent: [0.5, 0.1, 0.05],
                cause: Cause::Running.into(),
                reserved: 0,
            };
            frame(&h, Vec::new())
        }
        Signal::Trace => {
            let h = TraceHeader {
                common: common(source, seed, false),
                length: 3,
                camera: 0,
                image_width: 256,
                image_height: 256,
            };
            frame(&h, rng.floats(6))
        }
    }
}

fn example_context(source: Source, seed: u64) -> RawFrame {
    let mut dec = libero_decoding(DeltaFrame::Base, 0.5);
    for i in 0..7 {
        dec.low[i] = -1.0 + 0.01 * i as f32;
        dec.high[i] = 1.0 + 0.01 * i as f32;
    }
    let camera = |index: u32, mount: CameraMount, rows: u32| CameraInfo {
        camera_index: index,
        mount: mount.into(),
        convention: CameraConvention::OpenCv.into(),
        image_width: 256,
        image_height: 256,
        model_width: 224,
        model_height: 224,
        patch_size: 14,
        first_token: 1 + 4 * index,
        grid_rows: rows,
        grid_cols: 2,
        fx: 200.0,
        fy: 200.0,
        cx: 128.0,
        cy: 128.0,
        affine: [-0.875, 0.0, 224.0, 0.0, -0.875, 224.0],
        pose: ident(),
        ..Default::default()
    };
    let mut cameras = [CameraInfo::default(); 4];
    cameras[0] = camera(0, CameraMount::Static, 2);
    cameras[1] = camera(1, CameraMount::Wrist, 1);
    let mut objects = [ObjectBox::default(); 8];
    objects[0] = ObjectBox {
        object_id: 1,
        kind: ObjectKind::Target.into(),
        center: [0.5, 0.1, 0.05],
        half_extent: [0.03; 3],
    };
    let h = ContextHeader {
        common: common(source, seed, false),
        decoding: dec,
        n_cameras: 2,
        n_objects: 1,
        cameras,
        objects,
        mask_offset: 0,
        mask_bytes: 6,
    };
    frame(&h, vec![0, 1, 0, 0, 1, 1])
}

/// Applies `corruption` to an example frame of a VLA signal (`hidden`, `k_vis`, `q_act`,
/// `action`). Returns `None` for other signals.
pub fn corrupt(frame: &RawFrame, corruption: Corruption) -> Option<RawFrame> {
    let mut f = frame.clone();
    let limits = Limits::default();
    match frame.signal {
        Signal::Hidden => {
            let mut h: HiddenHeader = bytemuck::pod_read_unaligned(&f.header);
            match corruption {
                Corruption::ZeroDim => h.dim = 0,
                Corruption::OversizedDim => h.n_tokens = limits.max_tokens + 1,
                Corruption::UnknownCode => h.dtype = 77,
                _ => {}
            }
            apply_common(&mut h.common, &mut f.payload, 0, corruption);
            f.header = bytes_of(&h).to_vec();
        }
        Signal::KVis => {
            let mut h: KVisHeader = bytemuck::pod_read_unaligned(&f.header);
            match corruption {
                Corruption::ZeroDim => h.head_dim = 0,
                Corruption::OversizedDim => h.n_kv_heads = limits.max_heads + 1,
                Corruption::UnknownCode => h.rope_style = 9,
                _ => {}
            }
            apply_common(
                &mut h.common,
                &mut f.payload,
                h.k_offset as usize,
                corruption,
            );
            f.header = bytes_of(&h).to_vec();
        }
        Signal::QAct => {
            let mut h: QActHeader = bytemuck::pod_read_unaligned(&f.header);
            match corruption {
                Corruption::ZeroDim => h.n_act = 0,
                Corruption::OversizedDim => h.head_dim = limits.max_head_dim + 2,
                Corruption::UnknownCode => h.dtype = 0,
                _ => {}
            }
            apply_common(
                &mut h.common,
                &mut f.payload,
                h.q_offset as usize,
                corruption,
            );
            f.header = bytes_of(&h).to_vec();
        }
        Signal::Action => {
            let mut h: ActionHeader = bytemuck::pod_read_unaligned(&f.header);
            match corruption {
                Corruption::ZeroDim => h.chunk_len = 0,
                Corruption::OversizedDim => h.action_dim = 1000,
                Corruption::UnknownCode => h.action_space = 12,
                _ => {}
            }
            apply_common(
                &mut h.common,
                &mut f.payload,
                h.actions_offset as usize,
                corruption,
            );
            f.header = bytes_of(&h).to_vec();
        }
        _ => return None,
    }
    Some(f)
}

/// Corruptions that live in the common block or the payload bytes; `payload_len` states the
/// payload that is sent unless the corruption is a lying length.
fn apply_common(c: &mut Common, payload: &mut Vec<u8>, float_at: usize, corruption: Corruption) {
    c.payload_len = payload.len() as u64;
    match corruption {
        Corruption::LyingLength => c.payload_len += ipc_schemas::service::PAYLOAD_ALIGNMENT as u64,
        Corruption::WrongVersion => c.schema_version = SCHEMA_VERSION + 1,
        Corruption::WrongModel => c.model_id ^= 1,
        Corruption::ShortPayload => {
            payload.truncate(payload.len().saturating_sub(4));
            c.payload_len = payload.len() as u64;
        }
        Corruption::Nan => payload[float_at..float_at + 4].copy_from_slice(&f32::NAN.to_le_bytes()),
        Corruption::Inf => {
            payload[float_at + 4..float_at + 8].copy_from_slice(&f32::NEG_INFINITY.to_le_bytes())
        }
        _ => {}
    }
}
