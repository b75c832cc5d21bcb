//! Simulator profiles: the shapes, token layouts and positions of the VLAs vigil is built for.
//!
//! `openvla`: D 4096, 32 heads × 128 (MHA), one 224 px camera of 16 × 16 patches of 14 px;
//! the sequence is BOS, 256 patches, a 20-token prompt and 7 autoregressive action tokens, and
//! the emitting queries are those of the last prompt token and action tokens 1…6; one 7-dim
//! delta action per step. `pi0`: D 2048, 8 query heads over 1 KV head × 256 (MQA), three
//! cameras (one static, two on the wrist), a 48-token prompt, and an action expert whose 50
//! queries emit a chunk of 50 actions of which 5 are executed. `tiny`: small shapes for tests.

use ipc_schemas::CameraMount;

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
