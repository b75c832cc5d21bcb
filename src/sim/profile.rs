//! Simulator profiles: the shapes, token layouts and positions of the VLAs vigil is built for.
//!
//! `openvla`: D 4096, 32 heads × 128 (MHA), one 224 px camera of 16 × 16 patches of 14 px;
//! the sequence is BOS, 256 patches, a 20-token prompt and 7 autoregressive action tokens, and
//! the emitting queries are those of the last prompt token and action tokens 1…6; one 7-dim
//! delta action per step. `pi0`: D 2048, 8 query heads over 1 KV head × 256 (MQA), three
//! cameras (one static, two on the wrist), a 48-token prompt, and an action expert whose 50
//! queries emit a chunk of 50 actions of which 5 are executed. `tiny`: small shapes for tests.
//! Also the production defaults the simulator publishes in `context`: LIBERO-style action
//! decoding ([`libero_decoding`]) and an overhead camera ([`overhead_camera`]).

use ipc_schemas::*;

/// One camera of a profile.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraSpec {
    pub index: u32,
    pub mount: CameraMount,
    /// Square image and model input, pixels.
    pub image: u32,
    /// Patch size, pixels; the grid is (image / patch)².
    pub patch: u32,
    /// Static: camera position in the base frame. Wrist: offset from the tool in the EE frame.
    pub position: [f32; 3],
    /// Static: the base-frame point the camera looks at. Wrist: unused (looks along the tool).
    pub look_at: [f32; 3],
}

impl CameraSpec {
    pub fn grid(&self) -> u32 {
        self.image / self.patch
    }
}

/// Shapes and layout of a simulated VLA.
#[derive(Clone, Debug, PartialEq)]
pub struct Profile {
    pub name: &'static str,
    pub hidden_dim: usize,
    /// Layers whose hidden states are published.
    pub hidden_layers: Vec<u32>,
    /// Layers whose visual keys and action queries are published.
    pub attention_layers: Vec<u32>,
    /// The layer and head in which attention follows what the policy attends to.
    pub informative_layer: u32,
    pub informative_head: usize,
    pub n_heads: usize,
    pub n_kv_heads: usize,
    pub head_dim: usize,
    pub cameras: Vec<CameraSpec>,
    pub prompt_tokens: usize,
    /// Action tokens in the sequence (autoregressive) or action-expert queries (flow).
    pub action_tokens: usize,
    pub autoregressive: bool,
    pub chunk_len: usize,
    pub exec_horizon: usize,
    pub action_dim: usize,
    pub control_period_ns: u64,
}

/// An unknown profile name.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown profile {0:?}: expected tiny, openvla or pi0")]
pub struct UnknownProfile(pub String);

fn static_camera(index: u32, image: u32, patch: u32) -> CameraSpec {
    CameraSpec {
        index,
        mount: CameraMount::Static,
        image,
        patch,
        position: [1.05, 0.0, 0.55],
        look_at: [0.5, 0.0, 0.0],
    }
}

fn wrist_camera(index: u32, y: f32) -> CameraSpec {
    CameraSpec {
        index,
        mount: CameraMount::Wrist,
        image: 224,
        patch: 14,
        position: [0.0, y, -0.02],
        look_at: [0.0; 3],
    }
}

impl Profile {
    pub fn by_name(name: &str) -> Result<Profile, UnknownProfile> {
        match name {
            "tiny" => Ok(Profile {
                name: "tiny",
                hidden_dim: 64,
                hidden_layers: vec![1, 2],
                attention_layers: vec![1, 2],
                informative_layer: 2,
                informative_head: 1,
                n_heads: 4,
                n_kv_heads: 2,
                head_dim: 16,
                cameras: vec![static_camera(0, 64, 16)],
                prompt_tokens: 4,
                action_tokens: 3,
                autoregressive: true,
                chunk_len: 4,
                exec_horizon: 2,
                action_dim: 7,
                control_period_ns: 50_000_000,
            }),
            "openvla" => Ok(Profile {
                name: "openvla",
                hidden_dim: 4096,
                hidden_layers: vec![8, 16, 31],
                attention_layers: vec![8, 16],
                informative_layer: 16,
                informative_head: 11,
                n_heads: 32,
                n_kv_heads: 32,
                head_dim: 128,
                cameras: vec![static_camera(0, 224, 14)],
                prompt_tokens: 20,
                action_tokens: 7,
                autoregressive: true,
                chunk_len: 1,
                exec_horizon: 1,
                action_dim: 7,
                control_period_ns: 50_000_000,
            }),
            "pi0" => Ok(Profile {
                name: "pi0",
                hidden_dim: 2048,
                hidden_layers: vec![6, 12, 17],
                attention_layers: vec![6, 12],
                informative_layer: 12,
                informative_head: 3,
                n_heads: 8,
                n_kv_heads: 1,
                head_dim: 256,
                cameras: vec![
                    static_camera(0, 224, 14),
                    wrist_camera(1, 0.05),
                    wrist_camera(2, -0.05),
                ],
                prompt_tokens: 48,
                action_tokens: 50,
                autoregressive: false,
                chunk_len: 50,
                exec_horizon: 5,
                action_dim: 7,
                control_period_ns: 20_000_000,
            }),
            other => Err(UnknownProfile(other.to_string())),
        }
    }

    /// Visual tokens over all cameras.
    pub fn n_vis(&self) -> usize {
        self.cameras
            .iter()
            .map(|c| (c.grid() * c.grid()) as usize)
            .sum()
    }

    /// Tokens of the sequence: BOS, patches, prompt, and action tokens when autoregressive.
    pub fn n_tokens(&self) -> usize {
        1 + self.n_vis()
            + self.prompt_tokens
            + if self.autoregressive {
                self.action_tokens
            } else {
                0
            }
    }

    /// Emitting queries: autoregressive VLAs emit action token i from the position before it
    /// (the last prompt token, then action tokens 1…n−1); flow VLAs from every action query.
    pub fn n_act(&self) -> usize {
        self.action_tokens
    }

    /// Position ids of the visual keys (after BOS).
    pub fn key_positions(&self) -> Vec<i32> {
        (1..=self.n_vis() as i32).collect()
    }

    /// Positions a RoPE table must cover: every key's and every query's.
    pub fn positions(&self) -> usize {
        let last_query = self
            .query_positions()
            .last()
            .map_or(0, |&p| p.max(0) as usize);
        (last_query + 1).max(self.n_vis() + 1)
    }

    /// Position ids of the emitting queries.
    pub fn query_positions(&self) -> Vec<i32> {
        let first = (1 + self.n_vis() + self.prompt_tokens) as i32;
        if self.autoregressive {
            (first - 1..first - 1 + self.action_tokens as i32).collect()
        } else {
            (first..first + self.action_tokens as i32).collect()
        }
    }
}

/// A LIBERO-style decoding block: 7 dims (x y z, Euler x y z, gripper), bounds [−1, 1]
/// un-normalised except the gripper, 1 cm and 0.1 rad per unit, the gripper closed above
/// `threshold`.
pub fn libero_decoding(delta_frame: DeltaFrame, threshold: f32) -> ActionDecoding {
    let mut dec = ActionDecoding {
        action_dim: 7,
        action_space: ActionSpace::DeltaEe.into(),
        rotation_repr: RotationRepr::EulerXyz.into(),
        delta_frame: delta_frame.into(),
        translation_scale_m: 0.01,
        rotation_scale_rad: 0.1,
        gripper_index: 6,
        gripper_threshold: threshold,
        gripper_sign: 1.0,
        translation_index: 0,
        rotation_index: 3,
        ..Default::default()
    };
    for i in 0..7 {
        dec.low[i] = -1.0;
        dec.high[i] = 1.0;
        dec.unnormalize_mask[i] = u8::from(i < 6);
    }
    dec
}

/// A 256 × 256 camera 1 m above the base origin looking straight down (its z axis is the
/// base's −z), feeding a 224 × 224 model input of 16 × 16 patches of 14 px through `affine`.
pub fn overhead_camera(affine: [f32; 6]) -> (CameraInfo, Pose) {
    let cam = CameraInfo {
        convention: CameraConvention::OpenCv.into(),
        mount: CameraMount::Static.into(),
        image_width: 256,
        image_height: 256,
        model_width: 224,
        model_height: 224,
        patch_size: 14,
        grid_rows: 16,
        grid_cols: 16,
        fx: 200.0,
        fy: 200.0,
        cx: 128.0,
        cy: 128.0,
        affine,
        ..Default::default()
    };
    let pose = Pose {
        position: [0.0, 0.0, 1.0],
        quat_xyzw: [1.0, 0.0, 0.0, 0.0],
    };
    (cam, pose)
}
