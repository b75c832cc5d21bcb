//! One layer-step's attention maps for every query head, from a logged `k_vis` and `q_act`
//! pair: the same kernels as the sidecar ([`prepare_keys`], RoPE, [`targeted_attention`]),
//! run once per head instead of once for the selected head.
//!
//! Keys are widened, rotated (unless the VLA applied RoPE) and transposed for all KV heads;
//! queries likewise; then head h's map M_h (n_vis values, summing to 1 over the visual keys)
//! and, when the log-sum-exp was published, its vision share. Offline: buffers grow to the
//! largest shape seen instead of being sized at start-up.

use ipc_schemas::{CameraTokens, Dtype, KVisHeader, QActHeader, RopeStyle, MAX_CAMERAS};

use crate::kernels::attention::{
    prepare_keys, targeted_attention, AttentionError, Heads, Inputs, PrepareError, Scratch, Shape,
};
use crate::kernels::convert::{to_f32, ConvertError};
use crate::kernels::rope::{RopeError, RopeTable};

/// Why a frame pair gave no maps.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error("k_vis and q_act of layer {layer} disagree: {what}")]
    Mismatch { layer: u32, what: String },
    #[error("bad {field} code {code}")]
    Code { field: &'static str, code: u32 },
    #[error("{what} holds {got} bytes, not a whole number of {unit}-byte values")]
    Bytes {
        what: &'static str,
        got: usize,
        unit: usize,
    },
    #[error("k_vis: {0}")]
    Keys(#[from] PrepareError),
    #[error("q_act: {0}")]
    Convert(#[from] ConvertError),
    #[error("q_act: {0}")]
    Rope(#[from] RopeError),
    #[error("attention: {0}")]
    Attention(#[from] AttentionError),
    #[error("a position is negative")]
    Position,
    #[error("the maps are not finite")]
    NotFinite,
}

/// Every query head's map of one layer-step.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadMaps {
    pub layer: u32,
    /// The queries' `model_id` (it names the layer too).
    pub model_id: u64,
    pub n_heads: usize,
    pub n_vis: usize,
    /// The K block's camera table (where each camera's patch grid starts).
    pub cameras: [CameraTokens; MAX_CAMERAS],
    pub n_cameras: usize,
    /// [n_heads, n_vis]: head h's map, summing to 1.
    pub maps: Vec<f32>,
    /// Vision share per head, when the log-sum-exp was published.
    pub shares: Option<Vec<f32>>,
}

impl HeadMaps {
    pub fn head(&self, h: usize) -> &[f32] {
        &self.maps[h * self.n_vis..(h + 1) * self.n_vis]
    }
}

/// Reusable buffers and RoPE tables.
#[derive(Debug, Default)]
pub struct MapBuilder {
    kt: Vec<f32>,
    q: Vec<f32>,
    /// Tables by (head_dim, base bits); rebuilt larger when a position outgrows one.
    tables: Vec<(usize, u32, RopeTable)>,
    /// Scores scratch and the n_act × n_vis it holds.
    scratch: Option<(usize, Scratch)>,
}

fn values<T: bytemuck::Pod>(what: &'static str, bytes: &[u8]) -> Result<Vec<T>, MapError> {
    let unit = core::mem::size_of::<T>();
    if !bytes.len().is_multiple_of(unit) {
        return Err(MapError::Bytes {
            what,
            got: bytes.len(),
            unit,
        });
    }
    Ok(bytes
        .chunks_exact(unit)
        .map(bytemuck::pod_read_unaligned)
        .collect())
}

fn rope_style(code: u32) -> Result<RopeStyle, MapError> {
    RopeStyle::try_from(code).map_err(|_| MapError::Code {
        field: "rope_style",
        code,
    })
}

impl MapBuilder {
    /// The index of a table for (head_dim, base) covering positions up to `max_pos`.
    fn table(&mut self, head_dim: usize, base: f32, max_pos: usize) -> Result<usize, MapError> {
        let key = (head_dim, base.to_bits());
        let found = self.tables.iter().position(|(d, b, _)| (*d, *b) == key);
        if let Some(i) = found.filter(|&i| self.tables[i].2.max_positions() > max_pos) {
            return Ok(i);
        }
        // Powers of two, so a growing position rebuilds a table a few times at most.
        let n = max_pos.saturating_add(1).next_power_of_two().max(1024);
        let t = RopeTable::new(head_dim, base, n)?;
        Ok(match found {
            Some(i) => {
                self.tables[i].2 = t;
                i
            }
            None => {
                self.tables.push((head_dim, key.1, t));
                self.tables.len() - 1
            }
        })
    }

    /// Builds every head's map from one layer-step's `k_vis` (header, K bytes, position bytes)
    /// and `q_act` (header, Q bytes, position bytes, log-sum-exp bytes, empty when absent).
    pub fn maps(
        &mut self,
        kh: &KVisHeader,
        (k, k_pos): (&[u8], &[u8]),
        qh: &QActHeader,
        (q, q_pos, lse): (&[u8], &[u8], &[u8]),
    ) -> Result<HeadMaps, MapError> {
        let mismatch = |what: String| MapError::Mismatch {
            layer: qh.layer,
            what,
        };
        if kh.layer != qh.layer || kh.head_dim != qh.head_dim {
            return Err(mismatch(format!(
                "layer {} / {}, head_dim {} / {}",
                kh.layer, qh.layer, kh.head_dim, qh.head_dim
            )));
        }
        let n_cameras = kh.n_cameras as usize;
        if n_cameras == 0 || n_cameras > MAX_CAMERAS {
            return Err(mismatch(format!("{n_cameras} cameras in k_vis")));
        }
        let shape = Shape {
            n_act: qh.n_act as usize,
            n_heads: qh.n_heads as usize,
            n_kv_heads: kh.n_kv_heads as usize,
            head_dim: qh.head_dim as usize,
            n_vis: kh.n_vis as usize,
        };
        let k_dtype = Dtype::try_from(kh.dtype).map_err(|_| MapError::Code {
            field: "k_vis dtype",
            code: kh.dtype,
        })?;
        let q_dtype = Dtype::try_from(qh.dtype).map_err(|_| MapError::Code {
            field: "q_act dtype",
            code: qh.dtype,
        })?;
        let k_pos: Vec<i32> = values("k_vis positions", k_pos)?;
        let q_pos: Vec<i32> = values("q_act positions", q_pos)?;
        let max_pos = k_pos.iter().chain(&q_pos).copied().max().unwrap_or(0);
        let max_pos = usize::try_from(max_pos).map_err(|_| MapError::Position)?;
        let d = shape.head_dim;

        let n_k = shape.n_vis * shape.n_kv_heads * d;
        let n_q = shape.n_act * shape.n_heads * d;
        let mut kt = core::mem::take(&mut self.kt);
        let mut qf = core::mem::take(&mut self.q);
        kt.resize(n_k, 0.0);
        qf.resize(n_q, 0.0);
        let need = shape.n_act.saturating_mul(shape.n_vis);
        if self.scratch.as_ref().is_none_or(|(n, _)| *n < need) {
            self.scratch = Some((need, Scratch::new(shape.n_act, shape.n_vis)));
        }
        let result = (|| {
            let k_rope = match kh.rope_applied {
                0 => Some((
                    self.table(d, kh.rope_base, max_pos)?,
                    rope_style(kh.rope_style)?,
                )),
                _ => None,
            };
            prepare_keys(
                shape,
                Heads::Mean,
                k,
                k_dtype,
                &k_pos,
                k_rope.map(|(i, s)| (&self.tables[i].2, s)),
                &mut kt,
            )?;
            to_f32(q, q_dtype, &mut qf)?;
            if qh.rope_applied == 0 {
                let style = rope_style(qh.rope_style)?;
                let i = self.table(d, qh.rope_base, max_pos)?;
                self.tables[i]
                    .2
                    .rotate(&mut qf, shape.n_heads, &q_pos, style)?;
            }
            let lse: Option<Vec<f32>> = if lse.is_empty() {
                None
            } else {
                Some(values("lse", lse)?)
            };
            let (_, scratch) = self
                .scratch
                .get_or_insert_with(|| (need, Scratch::new(shape.n_act, shape.n_vis)));
            let mut maps = vec![0f32; shape.n_heads * shape.n_vis];
            let mut shares = lse.as_ref().map(|_| vec![0f32; shape.n_heads]);
            for (h, map) in maps.chunks_exact_mut(shape.n_vis.max(1)).enumerate() {
                let inputs = Inputs {
                    shape,
                    q: &qf,
                    kt: &kt,
                    scale: qh.softmax_scale,
                    heads: Heads::One(h),
                    lse: lse.as_deref(),
                };
                let share = targeted_attention(&inputs, scratch, map)?;
                if let (Some(s), Some(v)) = (shares.as_mut(), share) {
                    s[h] = v;
                }
            }
            if !maps.iter().all(|m| m.is_finite()) {
                return Err(MapError::NotFinite);
            }
            let mut cameras = [CameraTokens::default(); MAX_CAMERAS];
            cameras[..n_cameras].copy_from_slice(&kh.cameras[..n_cameras]);
            Ok(HeadMaps {
                layer: qh.layer,
                model_id: qh.common.model_id,
                n_heads: shape.n_heads,
                n_vis: shape.n_vis,
                cameras,
                n_cameras,
                maps,
                shares,
            })
        })();
        self.kt = kt;
        self.q = qf;
        result
    }
}
