//! Encoders of the log's derived records — per-role hidden means, attention-map images, rejected
//! frames, log lines — straight into a reused buffer, so recording allocates nothing per frame.
//!
//! Role means: a `hidden` frame of N token rows is reduced to the mean of each token role
//! (visual, text, action, and `other` for tokens outside every role, such as BOS) with its token
//! count, so the mean over any range made of whole roles is Σ count·mean / Σ count, and the mean
//! over every token as the sidecar takes it (`all`: what a head over every token reads, exact).
//! A frame the VLA already pooled (N = 1) gives one `pooled` role over its `pooled_range`.

use ipc_schemas::{Dtype, HiddenHeader, Signal};
use prost::encoding::{encode_key, encode_varint, encoded_len_varint, key_len, WireType};

use super::codec::{encode_tensor, Codec, TensorRef};
use crate::kernels::convert::to_f32;
use crate::kernels::pool::mean_pool;

const LEN: WireType = WireType::LengthDelimited;

/// One token role of a hidden-state frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Role {
    pub name: &'static str,
    pub start: u32,
    pub end: u32,
}

/// The roles of `h` (at most 7: three named roles and the gaps around them), in token order.
pub fn roles(h: &HiddenHeader) -> ([Option<Role>; 7], usize) {
    let mut out = [None; 7];
    if h.pooled != 0 || h.n_tokens == 1 {
        let r = h.pooled_range;
        out[0] = Some(Role {
            name: "pooled",
            start: r.start,
            end: r.end,
        });
        return (out, 1);
    }
    let n = h.n_tokens;
    let mut named = [("visual", h.visual), ("text", h.text), ("action", h.action)]
        .map(|(name, r)| (name, r.start.min(n), r.end.min(n)));
    named.sort_by_key(|&(_, s, _)| s);
    let mut k = 0;
    let mut at = 0;
    for (name, s, e) in named {
        if s >= e || s < at {
            continue;
        }
        if s > at {
            out[k] = Some(Role {
                name: "other",
                start: at,
                end: s,
            });
            k += 1;
        }
        out[k] = Some(Role {
            name,
            start: s,
            end: e,
        });
        k += 1;
        at = e;
    }
    if at < n {
        out[k] = Some(Role {
            name: "other",
            start: at,
            end: n,
        });
        k += 1;
    }
    (out, k)
}

fn string_field(number: u32, s: &str, out: &mut Vec<u8>) {
    encode_key(number, LEN, out);
    encode_varint(s.len() as u64, out);
    out.extend_from_slice(s.as_bytes());
}

fn varint_field(number: u32, v: u64, out: &mut Vec<u8>) {
    if v != 0 {
        encode_key(number, WireType::Varint, out);
        encode_varint(v, out);
    }
}

fn fixed32_field(number: u32, v: u32, out: &mut Vec<u8>) {
    encode_key(number, WireType::ThirtyTwoBit, out);
    out.extend_from_slice(&v.to_le_bytes());
}

fn tensor_len(t: &TensorRef) -> usize {
    let mut scratch_len = 0;
    let shape_len: usize = t.shape[..t.rank]
        .iter()
        .map(|&d| encoded_len_varint(d))
        .sum();
    for l in [t.name.len(), t.dtype.len(), shape_len, t.data.len()] {
        scratch_len += 1 + encoded_len_varint(l as u64) + l;
    }
    scratch_len
}

/// Why a hidden frame could not be reduced.
#[derive(Debug, thiserror::Error)]
pub enum PoolRecordError {
    #[error(transparent)]
    Pool(#[from] crate::kernels::pool::PoolError),
    #[error(transparent)]
    Convert(#[from] crate::kernels::convert::ConvertError),
    #[error(transparent)]
    Code(#[from] ipc_schemas::UnknownCode),
    #[error(transparent)]
    Encode(#[from] super::codec::CodecError),
}

/// Appends a `vigil.v1.PooledHidden` of the validated frame `h`/`payload` to `out`: its role
/// means, and for a frame of several rows the mean over every token (`all`); `means` is
/// scratch space that grows to 8 × dim once.
pub fn encode_pooled(
    codec: &Codec,
    h: &HiddenHeader,
    header: &[u8],
    payload: &[u8],
    means: &mut Vec<f32>,
    out: &mut Vec<u8>,
) -> Result<(), PoolRecordError> {
    let dim = h.dim as usize;
    let dtype = Dtype::try_from(h.dtype)?;
    let (roles, n) = roles(h);
    if means.len() < 8 * dim {
        means.resize(8 * dim, 0.0);
    }
    for (i, r) in roles.iter().take(n).flatten().enumerate() {
        let m = &mut means[i * dim..(i + 1) * dim];
        if h.n_tokens == 1 {
            to_f32(payload, dtype, m)?;
        } else {
            let range = r.start as usize..r.end as usize;
            mean_pool(payload, dtype, h.n_tokens as usize, dim, range, m)?;
        }
    }
    codec.encode_header_field(1, Signal::Hidden, header, out)?;
    for (i, r) in roles.iter().take(n).flatten().enumerate() {
        let mean = TensorRef {
            name: "mean",
            dtype: "f32",
            shape: [dim as u64, 0, 0],
            rank: 1,
            data: bytemuck::cast_slice(&means[i * dim..(i + 1) * dim]),
        };
        let count = u64::from(r.end.saturating_sub(r.start));
        let tl = tensor_len(&mean);
        let scalar = |n: u32, v: u64| {
            if v == 0 {
                0
            } else {
                key_len(n) + encoded_len_varint(v)
            }
        };
        let len = 1
            + encoded_len_varint(r.name.len() as u64)
            + r.name.len()
            + scalar(2, r.start.into())
            + scalar(3, r.end.into())
            + scalar(4, count)
            + 1
            + encoded_len_varint(tl as u64)
            + tl;
        encode_key(2, LEN, out);
        encode_varint(len as u64, out);
        string_field(1, r.name, out);
        varint_field(2, r.start.into(), out);
        varint_field(3, r.end.into(), out);
        varint_field(4, count, out);
        encode_tensor(5, &mean, out);
    }
    if h.n_tokens > 1 {
        // The sidecar's own pooling of a head over every token, not a recombination of the
        // roles: replay must hand that head the live row bit for bit.
        let all = &mut means[7 * dim..8 * dim];
        let n = h.n_tokens as usize;
        mean_pool(payload, dtype, n, dim, 0..n, all)?;
        let all = TensorRef {
            name: "all",
            dtype: "f32",
            shape: [dim as u64, 0, 0],
            rank: 1,
            data: bytemuck::cast_slice(all),
        };
        encode_tensor(3, &all, out);
    }
    Ok(())
}

fn timestamp(number: u32, ns: u64, out: &mut Vec<u8>) {
    let (secs, nanos) = (ns / 1_000_000_000, ns % 1_000_000_000);
    let len = (if secs == 0 {
        0
    } else {
        1 + encoded_len_varint(secs)
    }) + (if nanos == 0 {
        0
    } else {
        1 + encoded_len_varint(nanos)
    });
    encode_key(number, LEN, out);
    encode_varint(len as u64, out);
    varint_field(1, secs, out);
    varint_field(2, nanos, out);
}

/// Appends a `foxglove.RawImage` (32FC1) of one camera's f32 grid to `out`.
pub fn encode_image(ns: u64, camera: u32, rows: u32, cols: u32, grid: &[u8], out: &mut Vec<u8>) {
    timestamp(1, ns, out);
    fixed32_field(2, cols, out);
    fixed32_field(3, rows, out);
    string_field(4, "32FC1", out);
    fixed32_field(5, cols * 4, out);
    encode_key(6, LEN, out);
    encode_varint(grid.len() as u64, out);
    out.extend_from_slice(grid);
    const FRAMES: [&str; 4] = ["camera0", "camera1", "camera2", "camera3"];
    string_field(
        7,
        FRAMES.get(camera as usize).copied().unwrap_or("camera"),
        out,
    );
}

/// Appends a `vigil.v1.RejectedFrame` to `out`.
pub fn encode_rejected(
    service: &str,
    kind: &str,
    reason: &str,
    header: &[u8],
    payload: &[u8],
    out: &mut Vec<u8>,
) {
    string_field(1, service, out);
    string_field(2, kind, out);
    string_field(3, reason, out);
    for (n, b) in [(4, header), (5, payload)] {
        encode_key(n, LEN, out);
        encode_varint(b.len() as u64, out);
        out.extend_from_slice(b);
    }
}

/// `foxglove.Log` levels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogLevel {
    Info = 2,
    Warning = 3,
    Error = 4,
}

/// Appends a `foxglove.Log` line to `out`.
pub fn encode_log(ns: u64, level: LogLevel, name: &str, message: &str, out: &mut Vec<u8>) {
    timestamp(1, ns, out);
    varint_field(2, level as u64, out);
    string_field(3, message, out);
    string_field(4, name, out);
}
