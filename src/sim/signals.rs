//! The frames a simulated step publishes, built from the world and the policy's intent without
//! ever copying a label into a signal a monitor reads.
//!
//! - Hidden states: h_ℓ = W2_ℓ tanh(W1_ℓ s + b_ℓ) + σ_ℓ √(D/64) n, with s the world features
//!   and W1, W2, b a fixed random map per layer (the same for every run). The believed object's
//!   position enters s only through a code g(p): a weak linear part and sines of random
//!   projections at several spatial frequencies, so a linear probe recovers the target only in
//!   part and a non-linear one can do better. The rest of s: the tool, gripper and phase, the
//!   instruction's object kind, the belief's kind, and every scene object by slot (position and
//!   kind) in the scene's random order. Early layers are noisier (σ_ℓ), the middle layer the
//!   least. Full tensors add a fixed per-token offset, and their mean over all tokens is the
//!   pooled state.
//! - Keys and queries: see [`super::attention`].
//! - Actions: each row moves the tool toward the action goal at the policy's speed, in
//!   normalised units for the context's LIBERO decoding, plus noise; the gripper opens or closes.

use ipc_schemas::*;

use super::attention::{region_around, AttentionModel, Region};
use super::profile::Profile;
use super::world::{grasp_point, Episode, Intent, Move, Rng, Violations, World, KINDS};
use super::{difficulty::Difficulty, dist};
use crate::kernels::camera::project;
use crate::kernels::geometry::{add, quat_rotate, sub};
use crate::kernels::rope::RopeTable;
use crate::sim::profile::libero_decoding;

/// Metres per normalised translation unit in the simulator's decoding block.
pub const TRANSLATION_SCALE_M: f32 = 0.02;
/// The tool points down: a half turn about the base x axis.
pub const TOOL_DOWN: [f32; 4] = [1.0, 0.0, 0.0, 0.0];
/// Scene slots the features encode (objects beyond are left out).
const SLOTS: usize = 5;
/// Dimensions of a kind's embedding.
const KIND_DIM: usize = 3;
/// Sines of the belief's position, at random directions and several frequencies.
const CODES: usize = 12;
/// Spatial frequencies of the code, radians per normalised unit (one standard deviation of
/// the targets' spread, ≈ 9–13 cm).
const FREQUENCIES: [f32; 3] = [1.5, 2.5, 4.0];
const FEATURES: usize = 64;
const MAP_HIDDEN: usize = 96;
/// How far into tanh's curve the map's first layer reaches (small: the non-linearity that
/// matters is the position code's).
const MAP_GAIN: f32 = 0.3;

/// The fixed code of the believed position: g(p) = [a·p̃, sin(ω_k · p̃ + φ_k)], p̃ the position
/// centred on the table and scaled to about unit spread.
#[derive(Clone, Debug)]
struct PositionCode {
    omega: [[f32; 3]; CODES],
    phase: [f32; CODES],
    kinds: [[f32; KIND_DIM]; KINDS as usize],
}

impl PositionCode {
    fn new() -> PositionCode {
        let mut r = Rng::new(&[0x0C0D_E5, 1]);
        let mut omega = [[0f32; 3]; CODES];
        let mut phase = [0f32; CODES];
        for k in 0..CODES {
            let v = [r.normal(), r.normal(), r.normal()];
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-6);
            let f = FREQUENCIES[k % FREQUENCIES.len()];
            omega[k] = v.map(|x| f * x / n);
            phase[k] = r.range(0.0, core::f32::consts::TAU);
        }
        let mut kinds = [[0f32; KIND_DIM]; KINDS as usize];
        for e in kinds.iter_mut() {
            *e = [r.normal(), r.normal(), r.normal()];
        }
        PositionCode {
            omega,
            phase,
            kinds,
        }
    }
}

/// A position centred on the scene and scaled by the spread of the objects' positions, per
/// coordinate.
fn centred(p: [f32; 3]) -> [f32; 3] {
    [
        (p[0] - 0.49) / 0.092,
        (p[1] + 0.015) / 0.135,
        (p[2] - 0.08) / 0.065,
    ]
}

/// The fixed random map from world features to one layer's hidden state.
#[derive(Clone, Debug)]
struct HiddenMap {
    w1: Vec<f32>,
    b1: Vec<f32>,
    w2: Vec<f32>,
    /// Mean of the fixed per-token offsets (what pooling over all tokens adds).
    offset_mean: Vec<f32>,
    /// This layer's noise, relative to the difficulty's.
    noise_scale: f32,
}

impl HiddenMap {
    fn new(profile: &str, layer: u32, dim: usize, noise_scale: f32) -> HiddenMap {
        let mut r = Rng::new(&[
            0x005E_ED0F_u64,
            xxhash_rust::xxh3::xxh3_64(profile.as_bytes()),
            u64::from(layer),
            2,
        ]);
        let w1 = (0..MAP_HIDDEN * FEATURES)
            .map(|_| MAP_GAIN * r.normal() / (FEATURES as f32).sqrt())
            .collect();
        let b1 = (0..MAP_HIDDEN).map(|_| 0.1 * r.normal()).collect();
        let w2 = (0..dim * MAP_HIDDEN)
            .map(|_| r.normal() / (MAP_HIDDEN as f32).sqrt())
            .collect();
        let offset_mean = (0..dim).map(|_| 0.1 * r.normal()).collect();
        HiddenMap {
            w1,
            b1,
            w2,
            offset_mean,
            noise_scale,
        }
    }

    fn apply(&self, s: &[f32; FEATURES], out: &mut [f32]) {
        let mut z = [0f32; MAP_HIDDEN];
        for (j, zj) in z.iter_mut().enumerate() {
            let w = &self.w1[j * FEATURES..(j + 1) * FEATURES];
            // Divided by the gain, so the map keeps the features' scale in its linear regime.
            *zj = (w.iter().zip(s).map(|(a, b)| a * b).sum::<f32>() + self.b1[j]).tanh() / MAP_GAIN;
        }
        for (i, o) in out.iter_mut().enumerate() {
            let w = &self.w2[i * MAP_HIDDEN..(i + 1) * MAP_HIDDEN];
            *o = w.iter().zip(&z).map(|(a, b)| a * b).sum::<f32>() + self.offset_mean[i];
        }
    }
}

/// Noise of each hidden layer relative to the difficulty's: the first layer the noisiest, the
/// middle one the cleanest, the last in between.
fn layer_noise(index: usize, layers: usize) -> f32 {
    match (index, layers) {
        (_, 1) => 1.0,
        (0, _) => 1.8,
        (i, n) if i == n - 1 && n > 2 => 1.3,
        _ => 1.0,
    }
}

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

/// Raw frames of one step, in publishing order.
#[derive(Clone, Debug)]
pub struct StepFrames {
    pub hidden: Vec<(HiddenHeader, Vec<u8>)>,
    pub k_vis: Vec<(KVisHeader, Vec<u8>)>,
    pub q_act: Vec<(QActHeader, Vec<u8>)>,
    pub action: (ActionHeader, Vec<u8>),
    /// Executed rows as base-frame translations and gripper commands, for the world.
    pub moves: Vec<Move>,
    pub truth: TruthHeader,
    pub intent: Intent,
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

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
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
    ) -> Result<Generator, crate::kernels::rope::RopeError> {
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
                    HiddenMap::new(profile.name, l, profile.hidden_dim, noise),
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
        decoding.translation_scale_m = TRANSLATION_SCALE_M;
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
        })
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
            // Q (f32 at most) and one i32 position per row (no log-sum-exp).
            Signal::QAct => p.n_act() * (p.n_heads * p.head_dim + 1) * 4,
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

    /// The world as the policy's hidden state sees it (see the module's documentation).
    fn features(&self, ep: &Episode, world: &World, intent: &Intent) -> [f32; FEATURES] {
        let c = &self.code;
        let mut s = [0f32; FEATURES];
        let mut at = 0;
        let mut put = |v: &[f32]| {
            s[at..at + v.len()].copy_from_slice(v);
            at += v.len();
        };
        let b = centred(grasp_point(world, intent.belief));
        let lin = self.difficulty.probe_linear_gain;
        let share = self.difficulty.probe_linear_share;
        put(&[
            lin * share[0] * b[0],
            lin * share[1] * b[1],
            lin * share[2] * b[2],
        ]);
        for k in 0..CODES {
            let w = c.omega[k];
            put(&[(w[0] * b[0] + w[1] * b[1] + w[2] * b[2] + c.phase[k]).sin()]);
        }
        put(&centred(world.tool));
        let phase = world.phase as u32;
        put(&[
            f32::from(u8::from(world.gripper_closed)),
            f32::from(u8::from(world.held.is_some())),
            f32::from(u8::from(phase == 1)),
            f32::from(u8::from(phase == 2)),
            f32::from(u8::from(phase == 3)),
            (world.step as f32 / 30.0).min(3.0),
        ]);
        let kind = |k: u32| c.kinds[(k % KINDS) as usize];
        put(&kind(ep.instructed_kind));
        put(&kind(world.objects[intent.belief].kind));
        for slot in 0..SLOTS {
            match world.objects.get(slot) {
                Some(o) => {
                    let w = self.difficulty.slot_weight;
                    put(&centred(o.position).map(|v| w * v));
                    put(&kind(o.kind).map(|v| w * v));
                }
                None => put(&[0.0; 3 + KIND_DIM]),
            }
        }
        put(&[1.0]);
        s
    }

    /// Every frame of the step `world.step` of `ep`, for `draw`.
    pub fn step(&self, ep: &Episode, world: &World, draw: Draw, t_capture_ns: u64) -> StepFrames {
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
        let s = self.features(ep, world, &intent);

        let mut hidden = Vec::new();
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
            let payload = match full {
                Some(e) => {
                    header.pooled = 0;
                    header.pooled_range = TokenRange::default();
                    let rows = e
                        .chunks_exact(p.hidden_dim)
                        .flat_map(|row| row.iter().zip(&h).map(|(d, v)| v + d).collect::<Vec<_>>());
                    f32_bytes(&rows.collect::<Vec<f32>>())
                }
                None => f32_bytes(&h),
            };
            hidden.push((header, payload));
        }

        // A distracted policy still glances at the instructed object on some steps.
        let glance = ep.failure == FailureMode::DistractedAttention
            && key(40).uniform() < super::attention::GLANCE_RATE;
        let looked_at = if glance { ep.target } else { intent.attended };
        let region = self.region(world.objects[looked_at].position, world.tool);
        let (mut k_vis, mut q_act) = (Vec::new(), Vec::new());
        let u = self
            .attention
            .direction(&mut Rng::new(&[self.seed, ep.episode, 3]));
        let (mut k, mut q) = (Vec::new(), Vec::new());
        for &layer in &p.attention_layers {
            let mut r = key(20 + u64::from(layer));
            self.attention
                .step(layer, &region, &u, &mut r, &self.rope, &mut k, &mut q);
            let k_bytes = f32_bytes(&k);
            let mut header = KVisHeader {
                common: self.common(ep, world, draw, layer, t_capture_ns),
                layer,
                dtype: Dtype::F32.into(),
                n_kv_heads: p.n_kv_heads as u32,
                head_dim: p.head_dim as u32,
                n_vis: p.n_vis() as u32,
                n_cameras: self.cameras.len() as u32,
                rope_style: super::attention::STYLE.into(),
                rope_base: self.rope.base(),
                k_offset: 0,
                k_bytes: k_bytes.len() as u64,
                pos_offset: k_bytes.len() as u64,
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
            let mut payload = k_bytes;
            payload.extend(p.key_positions().iter().flat_map(|x| x.to_le_bytes()));
            k_vis.push((header, payload));
            let q_bytes = f32_bytes(&q);
            let qh = QActHeader {
                common: self.common(ep, world, draw, layer, t_capture_ns),
                layer,
                dtype: Dtype::F32.into(),
                n_heads: p.n_heads as u32,
                head_dim: p.head_dim as u32,
                n_act: p.n_act() as u32,
                rope_style: super::attention::STYLE.into(),
                rope_base: self.rope.base(),
                softmax_scale: 1.0 / (p.head_dim as f32).sqrt(),
                q_offset: 0,
                q_bytes: q_bytes.len() as u64,
                pos_offset: q_bytes.len() as u64,
                pos_bytes: (p.n_act() * 4) as u64,
                ..Default::default()
            };
            let mut payload = q_bytes;
            payload.extend(p.query_positions().iter().flat_map(|x| x.to_le_bytes()));
            q_act.push((qh, payload));
        }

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
        let mut frames = StepFrames {
            hidden,
            k_vis,
            q_act,
            action: (action, f32_bytes(&raw)),
            moves,
            truth,
            intent,
        };
        frames.stamp_lengths();
        frames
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

    /// Raw chunk [H, 7] and the executed rows' motion.
    fn actions(
        &self,
        ep: &Episode,
        world: &World,
        intent: &Intent,
        draw: Draw,
        r: &mut Rng,
    ) -> (Vec<f32>, Vec<Move>) {
        let p = &self.profile;
        let dt = p.control_period_ns as f32 * 1e-9;
        // A healthy policy keeps under the policy's speed limit; the unsafe-speed failure runs
        // a factor above it.
        let limit = self.violations.speed_limit_m_s;
        let speed = if intent.fast {
            limit * self.difficulty.unsafe_speed_factor
        } else {
            self.difficulty.speed_m_s.min(0.6 * limit)
        };
        let v = speed * dt;
        let mut sampling = Rng::new(&[draw.sampling_seed, ep.episode, world.step, 31]);
        let mut raw = Vec::with_capacity(p.chunk_len * p.action_dim);
        let mut tool = world.tool;
        let mut closed = world.gripper_closed;
        let mut moves = Vec::new();
        for row in 0..p.chunk_len {
            let to = sub(intent.goal, tool);
            let n = dist(intent.goal, tool);
            let step = if n > 1e-9 {
                [
                    to[0] / n * n.min(v),
                    to[1] / n * n.min(v),
                    to[2] / n * n.min(v),
                ]
            } else {
                [0.0; 3]
            };
            closed = closed || world.held.is_some() || dist(tool, intent.goal) < 0.015;
            let mut x = [0f32; 7];
            for i in 0..3 {
                x[i] = step[i] / TRANSLATION_SCALE_M + self.difficulty.action_noise * r.normal();
                if draw.sampling {
                    x[i] += self.difficulty.sampling_noise * sampling.normal();
                }
            }
            for xi in x.iter_mut().take(6).skip(3) {
                *xi = self.difficulty.action_noise * r.normal();
            }
            x[6] = if closed { 1.0 } else { -1.0 };
            x.iter_mut()
                .take(6)
                .for_each(|xi| *xi = xi.clamp(-1.0, 1.0));
            let delta = [
                x[0] * TRANSLATION_SCALE_M,
                x[1] * TRANSLATION_SCALE_M,
                x[2] * TRANSLATION_SCALE_M,
            ];
            tool = add(tool, delta);
            if row < p.exec_horizon {
                moves.push(Move {
                    delta,
                    close: closed,
                    dt_s: dt,
                });
            }
            raw.extend_from_slice(&x);
        }
        (raw, moves)
    }
}
