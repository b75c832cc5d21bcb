//! The frames a simulated step publishes, built from the world and the policy's intent without
//! ever copying a label into a signal a monitor reads.
//!
//! - Hidden states: see [`super::hidden`] (world features through a fixed random map per
//!   layer, plus noise). Full tensors add a fixed per-token offset, and their mean over all
//!   tokens is the pooled state.
//! - Keys and queries: see [`super::attention`].
//! - Actions: each row moves the tool toward the action goal at the policy's speed, in
//!   normalised units for the context's LIBERO decoding, plus noise; the gripper opens or closes.

use ipc_schemas::*;

use super::attention::{self, region_around, AttentionModel, AttentionModelError, Region};
use super::hidden::{layer_noise, HiddenMap, PositionCode};
use super::profile::Profile;
use super::world::{grasp_point, Episode, Intent, Move, Rng, Violations, World};
use super::{difficulty::Difficulty, dist};
use crate::kernels::camera::project;
use crate::kernels::geometry::{add, quat_rotate, sub};
use crate::kernels::rope::RopeTable;
use crate::sim::profile::libero_decoding;

mod chunk;

/// Metres per normalised translation unit in the simulator's decoding block, at a 50 ms control
/// period. The scale follows the period (`translation_scale_m`), so a normalised action means
/// the same speed on every profile and the action noise the same share of a row: at pi0's
/// 20 ms with a fixed scale the noise alone took 99 % of healthy episodes over the speed limit.
pub const TRANSLATION_SCALE_M: f32 = 0.02;

/// The decoding block's translation scale for a control period.
pub fn translation_scale_m(control_period_ns: u64) -> f32 {
    TRANSLATION_SCALE_M * (control_period_ns as f32 / 50e6)
}
/// The tool points down: a half turn about the base x axis.
pub const TOOL_DOWN: [f32; 4] = [1.0, 0.0, 0.0, 0.0];
/// One camera's geometry as published in `context`, and its mount.
#[derive(Clone, Debug)]
pub struct Camera {
    pub info: CameraInfo,
    /// First row of this camera's patches in the visual-key block.
    pub first_vis: usize,
}

/// The simulated VLA of one profile and role.
#[derive(Clone, Debug)]
pub struct Generator {
    pub profile: Profile,
    pub difficulty: Difficulty,
    pub seed: u64,
    pub strong: bool,
    pub cameras: Vec<Camera>,
    pub decoding: ActionDecoding,
    /// What the policy file makes a violation.
    pub violations: Violations,
    rope: RopeTable,
    maps: Vec<(u32, HiddenMap)>,
    code: PositionCode,
    attention: AttentionModel,
    /// Per layer, fixed zero-mean per-token deviations (n_tokens × dim) when publishing full
    /// hidden states; `None` publishes pooled rows.
    token_noise: Option<Vec<Vec<f32>>>,
    /// Whether steps carry `k_vis` and `q_act` (the attention model's cost dominates a step).
    tensors: bool,
}

/// Which draw of a step: a re-run with a fresh observation or sampling gets new noise.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Draw {
    pub attempt: u32,
    pub fresh_observation: bool,
    pub sampling: bool,
    pub sampling_seed: u64,
}

impl Draw {
    /// The first, greedy attempt.
    pub const FIRST: Draw = Draw {
        attempt: 0,
        fresh_observation: false,
        sampling: false,
        sampling_seed: 0,
    };

    fn observation(&self) -> u64 {
        if self.fresh_observation {
            u64::from(self.attempt)
        } else {
            0
        }
    }
}

/// Raw frames of one step, in publishing order. [`Generator::step_into`] refills one in place,
/// reusing its buffers, so a publishing loop does not allocate (and fault in) megabytes of key
/// payload every step.
#[derive(Clone, Debug, Default)]
pub struct StepFrames {
    pub hidden: Vec<(HiddenHeader, Vec<u8>)>,
    pub k_vis: Vec<(KVisHeader, Vec<u8>)>,
    pub q_act: Vec<(QActHeader, Vec<u8>)>,
    pub action: (ActionHeader, Vec<u8>),
    /// Executed rows as base-frame translations and gripper commands, for the world.
    pub moves: Vec<Move>,
    pub truth: TruthHeader,
    pub intent: Intent,
    /// Keys, queries and log-sum-exp of one layer before they become bytes.
    k: Vec<f32>,
    q: Vec<f32>,
    lse: Vec<f32>,
    scratch: attention::Scratch,
}

impl StepFrames {
    /// States each payload's length in its header's `payload_len`, as a publishing port would,
    /// so the frames validate as they are.
    fn stamp_lengths(&mut self) {
        fn stamp<H: SignalHeader>(frames: &mut [(H, Vec<u8>)]) {
            for (h, p) in frames {
                h.common_mut().payload_len = p.len() as u64;
            }
        }
        stamp(&mut self.hidden);
        stamp(&mut self.k_vis);
        stamp(&mut self.q_act);
        stamp(core::slice::from_mut(&mut self.action));
    }
}

/// Little-endian bytes of `v` (one copy on little-endian machines, which is every target
/// vigil builds for; the contract is little-endian).
fn f32_bytes(v: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * 4);
    append_f32(&mut out, v);
    out
}

fn append_f32(out: &mut Vec<u8>, v: &[f32]) {
    if cfg!(target_endian = "little") {
        out.extend_from_slice(bytemuck::cast_slice(v));
    } else {
        out.extend(v.iter().flat_map(|x| x.to_le_bytes()));
    }
}

/// The `i`-th payload buffer of `frames`, emptied (a new one past the end).
fn reuse<H>(frames: &mut [(H, Vec<u8>)], i: usize) -> Vec<u8> {
    let mut v = frames
        .get_mut(i)
        .map(|f| core::mem::take(&mut f.1))
        .unwrap_or_default();
    v.clear();
    v
}

/// `model_id` of the simulator's frames of `layer` (0 for `action`).
pub fn sim_model_id(profile: &str, layer: u32) -> u64 {
    hash::model_id(&format!("vigil-sim-{profile}"), layer, "mean")
}

impl Generator {
    /// A generator of `profile` whose violation failure modes break `policy`'s limits.
    pub fn new(
        profile: Profile,
        difficulty: Difficulty,
        seed: u64,
        strong: bool,
        policy: &crate::policy::Policy,
    ) -> Result<Generator, AttentionModelError> {
        let rope = RopeTable::new(profile.head_dim, 10_000.0, profile.positions())?;
        let n_layers = profile.hidden_layers.len();
        let maps = profile
            .hidden_layers
            .iter()
            .enumerate()
            .map(|(i, &l)| {
                let noise = layer_noise(i, n_layers);
                (
                    l,
                    HiddenMap::new(profile.name, i, l, profile.hidden_dim, noise),
                )
            })
            .collect();
        let attention = AttentionModel::new(&profile, &difficulty, &rope)?;
        let mut cameras = Vec::new();
        let mut first_vis = 0;
        let mut first_token = 1;
        for c in &profile.cameras {
            let g = c.grid();
            let pose = match c.mount {
                CameraMount::Static => Pose {
                    position: c.position,
                    quat_xyzw: super::robot::look_at_quat(c.position, c.look_at),
                },
                CameraMount::Wrist => Pose {
                    position: c.position,
                    quat_xyzw: [0.0, 0.0, 0.0, 1.0],
                },
            };
            let f = c.image as f32 * 0.9;
            let info = CameraInfo {
                camera_index: c.index,
                mount: c.mount.into(),
                convention: CameraConvention::OpenCv.into(),
                image_width: c.image,
                image_height: c.image,
                model_width: c.image,
                model_height: c.image,
                patch_size: c.patch,
                first_token,
                grid_rows: g,
                grid_cols: g,
                fx: f,
                fy: f,
                cx: c.image as f32 / 2.0,
                cy: c.image as f32 / 2.0,
                affine: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                pose,
                ..Default::default()
            };
            cameras.push(Camera { info, first_vis });
            first_vis += (g * g) as usize;
            first_token += g * g;
        }
        let mut decoding = libero_decoding(DeltaFrame::Base, 0.0);
        decoding.translation_scale_m = translation_scale_m(profile.control_period_ns);
        let violations = Violations::from_policy(policy);
        Ok(Generator {
            profile,
            difficulty,
            seed,
            strong,
            cameras,
            decoding,
            violations,
            rope,
            maps,
            code: PositionCode::new(),
            attention,
            token_noise: None,
            tensors: true,
        })
    }

    /// Leaves `k_vis` and `q_act` out of every step, for users of the hidden states, actions
    /// and outcomes only: every other frame is the same (the attention draws from streams of
    /// its own).
    pub fn without_attention(mut self) -> Self {
        self.tensors = false;
        self
    }

    /// Whether steps carry `k_vis` and `q_act`.
    pub fn publishes_attention(&self) -> bool {
        self.tensors
    }

    /// Publishes full hidden states (n_tokens × dim, every token) instead of pooled rows: each
    /// token is the pooled state plus a fixed deviation, zero-mean over the tokens, so the mean
    /// over all tokens is the pooled state and every token role has its own mean.
    pub fn with_full_hidden(mut self) -> Self {
        let (n, d) = (self.profile.n_tokens(), self.profile.hidden_dim);
        let noise = self
            .maps
            .iter()
            .map(|(layer, _)| {
                let mut r = Rng::new(&[0x0070_C3E5, u64::from(*layer), n as u64, d as u64]);
                // Role-dependent offsets plus token noise, then centred per column.
                let mut e: Vec<f32> = (0..n * d).map(|_| 0.05 * r.normal()).collect();
                for col in 0..d {
                    let mean = (0..n).map(|t| e[t * d + col]).sum::<f32>() / n as f32;
                    (0..n).for_each(|t| e[t * d + col] -= mean);
                }
                e
            })
            .collect();
        self.token_noise = Some(noise);
        self
    }

    /// Bytes of one `hidden` payload.
    /// The largest payload this generator publishes on `signal`, bytes: what its publishers
    /// reserve (iceoryx2 preallocates every sample at this size).
    pub fn max_payload(&self, signal: Signal) -> usize {
        let p = &self.profile;
        match signal {
            Signal::Hidden => self.hidden_bytes(),
            // K (f32 at most) and one i32 position per row.
            Signal::KVis => p.n_vis() * (p.n_kv_heads * p.head_dim + 1) * 4,
            // Q (f32 at most), one i32 position per row and one f32 log-sum-exp per head.
            Signal::QAct => p.n_act() * (p.n_heads * p.head_dim + 1 + p.n_heads) * 4,
            Signal::Action => p.chunk_len * p.action_dim * 4,
            _ => 0,
        }
    }

    pub fn hidden_bytes(&self) -> usize {
        let rows = if self.token_noise.is_some() {
            self.profile.n_tokens()
        } else {
            1
        };
        rows * self.profile.hidden_dim * 4
    }

    pub fn source(&self) -> Source {
        if self.strong {
            Source::Strong
        } else {
            Source::Base
        }
    }

    fn common(
        &self,
        ep: &Episode,
        world: &World,
        draw: Draw,
        layer: u32,
        t_capture_ns: u64,
    ) -> Common {
        let mut c = Common::new(self.source(), ep.episode, world.step, draw.attempt);
        c.model_id = sim_model_id(self.profile.name, layer);
        c.t_capture_ns = t_capture_ns;
        c
    }

    /// The base-frame pose of camera `i` with the tool at `tool`.
    pub fn camera_pose(&self, i: usize, tool: [f32; 3]) -> Pose {
        let info = &self.cameras[i].info;
        if info.mount == u32::from(CameraMount::Wrist) {
            let position = add(tool, quat_rotate(TOOL_DOWN, info.pose.position));
            Pose {
                position,
                quat_xyzw: TOOL_DOWN,
            }
        } else {
            info.pose
        }
    }

    /// Every frame of the step `world.step` of `ep`, for `draw`.
    pub fn step(&self, ep: &Episode, world: &World, draw: Draw, t_capture_ns: u64) -> StepFrames {
        let mut out = StepFrames::default();
        self.step_into(ep, world, draw, t_capture_ns, &mut out);
        out
    }

    /// [`Generator::step`] into `out`, reusing its buffers.
    pub fn step_into(
        &self,
        ep: &Episode,
        world: &World,
        draw: Draw,
        t_capture_ns: u64,
        out: &mut StepFrames,
    ) {
        let p = &self.profile;
        let intent = super::world::intent(ep, world);
        let key = |purpose: u64| {
            Rng::new(&[
                self.seed,
                ep.episode,
                world.step,
                draw.observation(),
                purpose,
                u64::from(self.strong),
            ])
        };
        let s = self.code.features(&self.difficulty, ep, world, &intent);

        let mut hidden = Vec::with_capacity(self.maps.len());
        let mut noise = key(10);
        for (li, (layer, map)) in self.maps.iter().enumerate() {
            let mut h = vec![0f32; p.hidden_dim];
            map.apply(&s, &mut h);
            let sigma = self.difficulty.hidden_noise
                * map.noise_scale
                * (p.hidden_dim as f32 / 64.0).sqrt();
            h.iter_mut().for_each(|v| *v += sigma * noise.normal());
            let full = self.token_noise.as_ref().map(|t| &t[li]);
            let n = full.map_or(1, |_| p.n_tokens());
            let mut header = HiddenHeader {
                common: self.common(ep, world, draw, *layer, t_capture_ns),
                layer: *layer,
                dtype: Dtype::F32.into(),
                n_tokens: n as u32,
                dim: p.hidden_dim as u32,
                visual: TokenRange {
                    start: 1,
                    end: 1 + p.n_vis() as u32,
                },
                text: TokenRange {
                    start: 1 + p.n_vis() as u32,
                    end: (1 + p.n_vis() + p.prompt_tokens) as u32,
                },
                action: TokenRange {
                    start: (1 + p.n_vis() + p.prompt_tokens) as u32,
                    end: p.n_tokens() as u32,
                },
                pooled: 1,
                pooled_range: TokenRange {
                    start: 0,
                    end: p.n_tokens() as u32,
                },
                ..Default::default()
            };
            let mut payload = reuse(&mut out.hidden, li);
            match full {
                Some(e) => {
                    header.pooled = 0;
                    header.pooled_range = TokenRange::default();
                    for row in e.chunks_exact(p.hidden_dim) {
                        for (d, v) in row.iter().zip(&h) {
                            payload.extend_from_slice(&(v + d).to_le_bytes());
                        }
                    }
                }
                None => append_f32(&mut payload, &h),
            }
            hidden.push((header, payload));
        }

        // A distracted policy still glances at the instructed object on some steps.
        let glance = ep.failure == FailureMode::DistractedAttention
            && key(40).uniform() < attention::GLANCE_RATE;
        let looked_at = if glance { ep.target } else { intent.attended };
        let region = self.region(world.objects[looked_at].position, world.tool);
        let n_att = p.attention_layers.len();
        let (mut k_vis, mut q_act) = (Vec::with_capacity(n_att), Vec::with_capacity(n_att));
        let u = self
            .attention
            .direction(&mut Rng::new(&[self.seed, ep.episode, 3]));
        let (mut k, mut q, mut lse) = (
            core::mem::take(&mut out.k),
            core::mem::take(&mut out.q),
            core::mem::take(&mut out.lse),
        );
        let layers = if self.tensors {
            &p.attention_layers[..]
        } else {
            &[]
        };
        for (ai, &layer) in layers.iter().enumerate() {
            let (mut r, mut sink) = (key(20 + u64::from(layer)), key(60 + u64::from(layer)));
            self.attention.step(
                layer,
                &region,
                &u,
                (&mut r, &mut sink),
                &self.rope,
                &mut out.scratch,
                (&mut k, &mut q, &mut lse),
            );
            let k_len = k.len() * 4;
            let mut header = KVisHeader {
                common: self.common(ep, world, draw, layer, t_capture_ns),
                layer,
                dtype: Dtype::F32.into(),
                n_kv_heads: p.n_kv_heads as u32,
                head_dim: p.head_dim as u32,
                n_vis: p.n_vis() as u32,
                n_cameras: self.cameras.len() as u32,
                rope_style: attention::STYLE.into(),
                rope_base: self.rope.base(),
                k_offset: 0,
                k_bytes: k_len as u64,
                pos_offset: k_len as u64,
                pos_bytes: (p.n_vis() * 4) as u64,
                ..Default::default()
            };
            for (i, c) in self.cameras.iter().enumerate() {
                header.cameras[i] = CameraTokens {
                    camera_index: c.info.camera_index,
                    first_vis: c.first_vis as u32,
                    grid_rows: c.info.grid_rows,
                    grid_cols: c.info.grid_cols,
                };
            }
            let mut payload = reuse(&mut out.k_vis, ai);
            append_f32(&mut payload, &k);
            payload.extend(
                self.attention
                    .key_positions()
                    .iter()
                    .flat_map(|x| x.to_le_bytes()),
            );
            k_vis.push((header, payload));
            let q_len = q.len() * 4;
            let qh = QActHeader {
                common: self.common(ep, world, draw, layer, t_capture_ns),
                layer,
                dtype: Dtype::F32.into(),
                n_heads: p.n_heads as u32,
                head_dim: p.head_dim as u32,
                n_act: p.n_act() as u32,
                rope_style: attention::STYLE.into(),
                rope_base: self.rope.base(),
                softmax_scale: 1.0 / (p.head_dim as f32).sqrt(),
                q_offset: 0,
                q_bytes: q_len as u64,
                pos_offset: q_len as u64,
                pos_bytes: (p.n_act() * 4) as u64,
                lse_present: 1,
                lse_offset: (q_len + p.n_act() * 4) as u64,
                lse_bytes: (lse.len() * 4) as u64,
                ..Default::default()
            };
            let mut payload = reuse(&mut out.q_act, ai);
            append_f32(&mut payload, &q);
            payload.extend(
                self.attention
                    .query_positions()
                    .iter()
                    .flat_map(|x| x.to_le_bytes()),
            );
            append_f32(&mut payload, &lse);
            q_act.push((qh, payload));
        }
        (out.k, out.q, out.lse) = (k, q, lse);

        let (raw, moves) = self.actions(ep, world, &intent, draw, &mut key(30));
        let action = ActionHeader {
            common: self.common(ep, world, draw, 0, t_capture_ns),
            chunk_len: p.chunk_len as u32,
            exec_horizon: p.exec_horizon as u32,
            action_dim: p.action_dim as u32,
            action_space: ActionSpace::DeltaEe.into(),
            dtype: Dtype::F32.into(),
            control_period_ns: p.control_period_ns,
            actions_offset: 0,
            actions_bytes: (raw.len() * 4) as u64,
            ..Default::default()
        };
        let mut tc = Common::new(self.source(), ep.episode, world.step, draw.attempt);
        tc.t_capture_ns = t_capture_ns;
        let truth = TruthHeader {
            common: tc,
            failure_mode: ep.failure.into(),
            phase: world.phase.into(),
            target_object: world.objects[ep.target].id,
            attended_object: world.objects[looked_at].id,
            attention_layer: p.informative_layer,
            attention_head: p.informative_head as u32,
            target: grasp_point(world, ep.target),
            intent: intent.goal,
            cause: {
                let mut after = world.clone();
                super::world::advance(ep, &mut after, &moves, &self.difficulty);
                after.cause(ep).into()
            },
            reserved: 0,
        };
        out.hidden = hidden;
        out.k_vis = k_vis;
        out.q_act = q_act;
        out.action = (action, f32_bytes(&raw));
        out.moves = moves;
        out.truth = truth;
        out.intent = intent;
        out.stamp_lengths();
    }

    /// Visual-key rows near where `point` projects, in every camera that sees it, with their
    /// distance in patches.
    fn region(&self, point: [f32; 3], tool: [f32; 3]) -> Region {
        let mut out = Region::new();
        for (i, c) in self.cameras.iter().enumerate() {
            let Ok(pr) = project(point, &c.info, &self.camera_pose(i, tool)) else {
                continue;
            };
            let patch = c.info.patch_size.max(1) as f32;
            let (row, col) = (pr.model_px[1] / patch, pr.model_px[0] / patch);
            region_around(c.first_vis, c.info.grid_rows as usize, row, col, &mut out);
        }
        out
    }
}
