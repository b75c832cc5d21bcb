//! Headers of the frames a VLA publishes: `hidden`, `k_vis`, `q_act`, `action`, `context`.
//!
//! Each header is the iceoryx2 user header of a `[u8]` slice service; the payload is raw
//! little-endian tensor bytes laid out as the header says. Sections of multi-part payloads are
//! addressed by byte offset and length from the payload start, so a receiver never guesses.
//! Only these frames carry a `model_id` (ipc-schemas/README.md).

use iceoryx2::prelude::ZeroCopySend;

use crate::contract;

/// Most cameras a frame describes.
pub const MAX_CAMERAS: usize = 4;
/// Most action dimensions the decoding block describes.
pub const MAX_ACTION_DIM: usize = 32;
/// Most object boxes in `context`.
pub const MAX_OBJECTS: usize = 8;

contract! {
    /// The block every header starts with. Step identity is (episode, step, attempt, source).
    #[type_name = "vigil::Common/v4", size = 64, align = 8]
    pub struct Common {
        /// `SCHEMA_VERSION` of the writer; a receiver rejects any other value.
        pub schema_version: u32,
        /// `Source` code of the model whose step this is (`none` for robot and operator frames).
        pub source: u32,
        /// Episode id, chosen by the operator/task system (see `episode`).
        pub episode: u64,
        /// Step index within the episode, from 0.
        pub step: u64,
        /// Re-run count of this step, 0 for the first attempt.
        pub attempt: u32,
        /// Zero.
        pub reserved0: u32,
        /// xxh3-64 of `<checkpoint>|<layer>|<pooling>` for VLA frames; 0 for all others.
        pub model_id: u64,
        /// CLOCK_MONOTONIC ns of the camera exposure the step answers.
        pub t_capture_ns: u64,
        /// CLOCK_MONOTONIC ns at which the frame was sent.
        pub t_publish_ns: u64,
        /// Bytes of payload; the slice holds `payload_len.div_ceil(64)` 64-byte blocks (see
        /// `service::PayloadBlock`). Set by the publishing port.
        pub payload_len: u64,
    }
}

contract! {
    /// A half-open token index range [start, end) in the VLA's sequence.
    #[type_name = "vigil::TokenRange/v4", size = 8, align = 4]
    pub struct TokenRange {
        /// First token index.
        pub start: u32,
        /// One past the last token index.
        pub end: u32,
    }
}

contract! {
    /// Header of `hidden`: one layer's hidden states. Payload: n_tokens × dim, row-major, `dtype`.
    #[type_name = "vigil::HiddenHeader/v4", size = 120, align = 8]
    pub struct HiddenHeader {
        /// Common block.
        pub common: Common,
        /// Layer index ℓ (0 = embeddings).
        pub layer: u32,
        /// `Dtype` code of the payload.
        pub dtype: u32,
        /// Rows N in the payload; 1 when `pooled`.
        pub n_tokens: u32,
        /// Hidden size D.
        pub dim: u32,
        /// Visual tokens of the full sequence.
        pub visual: TokenRange,
        /// Text (prompt) tokens of the full sequence.
        pub text: TokenRange,
        /// Action tokens of the full sequence.
        pub action: TokenRange,
        /// 1 when the VLA mean-pooled on its side (payload is one row), else 0.
        pub pooled: u32,
        /// Zero.
        pub reserved: u32,
        /// Token range the VLA pooled over when `pooled`, else zero. A receiver judges only
        /// the range its model was trained on (vigil: the heads' manifest `tokens`; null = every
        /// token, start 0 and end at or past the last role) and refuses others (`pooled_range`).
        pub pooled_range: TokenRange,
    }
}

contract! {
    /// Where one camera's tokens sit in a visual-key block.
    #[type_name = "vigil::CameraTokens/v4", size = 16, align = 4]
    pub struct CameraTokens {
        /// Camera index, as in `context`.
        pub camera_index: u32,
        /// Row of this camera's first patch within the K block (0..n_vis).
        pub first_vis: u32,
        /// Patch grid rows; the camera has grid_rows × grid_cols rows in K, row-major.
        pub grid_rows: u32,
        /// Patch grid columns.
        pub grid_cols: u32,
    }
}

contract! {
    /// Header of `k_vis`: one layer's visual keys, after the prefill.
    /// Payload: K [n_vis, n_kv_heads, head_dim] in `dtype` at `k_offset`, then position ids
    /// (i32, n_vis) at `pos_offset`.
    #[type_name = "vigil::KVisHeader/v4", size = 200, align = 8]
    pub struct KVisHeader {
        /// Common block.
        pub common: Common,
        /// Layer index.
        pub layer: u32,
        /// `Dtype` code of K.
        pub dtype: u32,
        /// Key/value heads.
        pub n_kv_heads: u32,
        /// Head dimension (even).
        pub head_dim: u32,
        /// Visual key rows over all cameras.
        pub n_vis: u32,
        /// Valid entries of `cameras`.
        pub n_cameras: u32,
        /// 1 when RoPE is already applied to K, else 0.
        pub rope_applied: u32,
        /// `RopeStyle` code.
        pub rope_style: u32,
        /// RoPE base θ (e.g. 10000).
        pub rope_base: f32,
        /// Zero.
        pub reserved: u32,
        /// Camera table.
        pub cameras: [CameraTokens; 4],
        /// Byte offset of K in the payload.
        pub k_offset: u64,
        /// Byte length of K.
        pub k_bytes: u64,
        /// Byte offset of the i32 position ids.
        pub pos_offset: u64,
        /// Byte length of the position ids.
        pub pos_bytes: u64,
    }
}

contract! {
    /// Header of `q_act`: the emitting action queries of one layer, after decoding.
    /// Payload: Q [n_act, n_heads, head_dim] in `dtype`, position ids (i32, n_act), and when
    /// `lse_present` the f32 log-sum-exp per (row, head) over the full key set.
    #[type_name = "vigil::QActHeader/v4", size = 152, align = 8]
    pub struct QActHeader {
        /// Common block.
        pub common: Common,
        /// Layer index.
        pub layer: u32,
        /// `Dtype` code of Q.
        pub dtype: u32,
        /// Query heads (a multiple of k_vis n_kv_heads).
        pub n_heads: u32,
        /// Head dimension.
        pub head_dim: u32,
        /// Emitting query rows.
        pub n_act: u32,
        /// 1 when RoPE is already applied to Q, else 0.
        pub rope_applied: u32,
        /// `RopeStyle` code.
        pub rope_style: u32,
        /// RoPE base θ.
        pub rope_base: f32,
        /// Softmax scale applied to QKᵀ (usually 1/√head_dim).
        pub softmax_scale: f32,
        /// 1 when the log-sum-exp section is present, else 0.
        pub lse_present: u32,
        /// Byte offset of Q.
        pub q_offset: u64,
        /// Byte length of Q.
        pub q_bytes: u64,
        /// Byte offset of the i32 position ids.
        pub pos_offset: u64,
        /// Byte length of the position ids.
        pub pos_bytes: u64,
        /// Byte offset of the log-sum-exp section.
        pub lse_offset: u64,
        /// Byte length of the log-sum-exp section (0 when absent).
        pub lse_bytes: u64,
    }
}

contract! {
    /// Header of `action`: one action chunk as the model emits it (normalised).
    /// Payload: H × d_a f32 at `actions_offset`, then optional per-dim token entropy H × d_a f32.
    #[type_name = "vigil::ActionHeader/v4", size = 128, align = 8]
    pub struct ActionHeader {
        /// Common block.
        pub common: Common,
        /// Chunk length H.
        pub chunk_len: u32,
        /// Executed horizon H_exec ≤ H.
        pub exec_horizon: u32,
        /// Action dim d_a.
        pub action_dim: u32,
        /// `ActionSpace` code.
        pub action_space: u32,
        /// `Dtype` code; only f32 is accepted.
        pub dtype: u32,
        /// 1 when the entropy section is present.
        pub entropy_present: u32,
        /// Control period of one chunk row, ns.
        pub control_period_ns: u64,
        /// Byte offset of the actions.
        pub actions_offset: u64,
        /// Byte length of the actions.
        pub actions_bytes: u64,
        /// Byte offset of the entropy section.
        pub entropy_offset: u64,
        /// Byte length of the entropy section (0 when absent).
        pub entropy_bytes: u64,
    }
}

contract! {
    /// A rigid pose: position in metres and unit quaternion in x, y, z, w order.
    #[type_name = "vigil::Pose/v4", size = 28, align = 4]
    pub struct Pose {
        /// x, y, z in metres.
        pub position: [f32; 3],
        /// Unit quaternion, x y z w order.
        pub quat_xyzw: [f32; 4],
    }
}

contract! {
    /// How to turn raw model outputs into metric commands (OpenVLA/LIBERO convention).
    /// Un-normalised a_i = 0.5 (x_i + 1)(high_i − low_i) + low_i where the mask is 1, else x_i.
    #[type_name = "vigil::ActionDecoding/v4", size = 336, align = 4]
    pub struct ActionDecoding {
        /// Valid dims d_a.
        pub action_dim: u32,
        /// `ActionSpace` code.
        pub action_space: u32,
        /// `RotationRepr` code.
        pub rotation_repr: u32,
        /// `DeltaFrame` code.
        pub delta_frame: u32,
        /// Controller scale: metres per un-normalised translation unit.
        pub translation_scale_m: f32,
        /// Controller scale: radians per un-normalised rotation unit.
        pub rotation_scale_rad: f32,
        /// Index of the gripper dim, −1 when none.
        pub gripper_index: i32,
        /// Gripper threshold on the un-normalised value.
        pub gripper_threshold: f32,
        /// +1: closed when value > threshold; −1: closed when value < threshold.
        pub gripper_sign: f32,
        /// Index of the first of the three translation dims.
        pub translation_index: u32,
        /// Index of the first rotation dim.
        pub rotation_index: u32,
        /// Zero.
        pub reserved: u32,
        /// Per-dim low bound (q01), first action_dim entries valid.
        pub low: [f32; 32],
        /// Per-dim high bound (q99).
        pub high: [f32; 32],
        /// 1 where the dim is un-normalised, 0 where it passes through.
        pub unnormalize_mask: [u8; 32],
    }
}

contract! {
    /// One camera's geometry, in `context`.
    #[type_name = "vigil::CameraInfo/v4", size = 144, align = 4]
    pub struct CameraInfo {
        /// Camera index, referenced by `k_vis`, `robot_state` and `attention_map`.
        pub camera_index: u32,
        /// `CameraMount` code.
        pub mount: u32,
        /// `CameraConvention` code (OpenCV: x right, y down, z forward).
        pub convention: u32,
        /// Image width in pixels.
        pub image_width: u32,
        /// Image height in pixels.
        pub image_height: u32,
        /// Model-input width in pixels.
        pub model_width: u32,
        /// Model-input height in pixels.
        pub model_height: u32,
        /// Patch size in model-input pixels.
        pub patch_size: u32,
        /// Sequence index of this camera's first patch token.
        pub first_token: u32,
        /// Patch grid rows.
        pub grid_rows: u32,
        /// Patch grid columns.
        pub grid_cols: u32,
        /// Zero.
        pub reserved0: u32,
        /// Focal length x, pixels.
        pub fx: f32,
        /// Focal length y, pixels.
        pub fy: f32,
        /// Principal point x, pixels.
        pub cx: f32,
        /// Principal point y, pixels.
        pub cy: f32,
        /// OpenCV distortion k1, k2, p1, p2, k3.
        pub distortion: [f32; 5],
        /// Zero.
        pub reserved1: u32,
        /// Image pixel → model-input pixel, 2×3 row-major: [u' v']ᵀ = A [u v 1]ᵀ (crop, resize, rotation).
        pub affine: [f32; 6],
        /// Static: T_base←cam. Wrist: T_ee←cam (per-step T_base←cam in `robot_state`).
        pub pose: Pose,
        /// Zero.
        pub reserved2: u32,
    }
}

contract! {
    /// An axis-aligned object box in the base frame.
    #[type_name = "vigil::ObjectBox/v4", size = 32, align = 4]
    pub struct ObjectBox {
        /// Object id.
        pub object_id: u32,
        /// `ObjectKind` code.
        pub kind: u32,
        /// Centre, metres.
        pub center: [f32; 3],
        /// Half extents, metres.
        pub half_extent: [f32; 3],
    }
}

contract! {
    /// Header of `context`: per episode or on change. Payload: optional target masks, one u8 per
    /// patch (1 = in Ω) for each camera in table order, at `mask_offset`.
    #[type_name = "vigil::ContextHeader/v4", size = 1256, align = 8]
    pub struct ContextHeader {
        /// Common block.
        pub common: Common,
        /// Action decoding block.
        pub decoding: ActionDecoding,
        /// Valid entries of `cameras`.
        pub n_cameras: u32,
        /// Valid entries of `objects`.
        pub n_objects: u32,
        /// Camera table.
        pub cameras: [CameraInfo; 4],
        /// Object boxes.
        pub objects: [ObjectBox; 8],
        /// Byte offset of the target masks.
        pub mask_offset: u64,
        /// Byte length of the target masks (0 when absent).
        pub mask_bytes: u64,
    }
}
