//! The `pooled` tensor policy's records read back: a `vigil.v1.PooledHidden` (a `hidden`
//! frame's header, its per-role means and its mean over every token, written by
//! [`super::encoders::encode_pooled`]) turned into the `hidden` frame the sidecar judges the
//! same way: one f32 row over the token range its heads read. Replay feeds these to the probe
//! and SAFE heads, so a log of kilobytes per step instead of megabytes replays them bit for bit:
//!
//! - a frame of one row (the VLA pooled it, or sent one token): that row, header unchanged but
//!   for the dtype — the sidecar checks its `pooled_range` against the heads' as it did live;
//! - full token rows and heads over every token (`tokens: null`): the `all` mean, which the
//!   recorder took with the sidecar's own pooling, as a frame pooled over `[0, n_tokens)`;
//! - full token rows and heads over `[a, b)`: the role whose range that is.
//!
//! Any other range is not in the log (Σ count·mean / Σ count of several roles differs from the
//! mean over their tokens by rounding), and [`PooledError`] says so.

use ipc_schemas::{Dtype, HiddenHeader, Signal, TokenRange};
use prost::Message;

use super::codec::{Codec, CodecError};
use super::pb;

/// Why a pooled record gives no frame.
#[derive(Debug, thiserror::Error)]
pub enum PooledError {
    #[error(transparent)]
    Codec(#[from] CodecError),
    #[error("the pooled record does not decode: {0}")]
    Decode(String),
    #[error("the pooled record's `{role}` mean has {found} bytes, not dim {dim} × 4")]
    Length {
        role: String,
        found: usize,
        dim: u32,
    },
    #[error("the pooled record has no mean over every token (a log recorded before vigil kept one): record with --tensors all to replay a head over every token")]
    NoAll,
    #[error("the pooled record has no role over tokens {a}..{b} (its roles: {roles}): only a head over every token or over one whole role replays from a pooled log")]
    NoRole { a: u32, b: u32, roles: String },
    #[error("the pooled record has no `pooled` row")]
    NoRow,
}

/// A decoded `vigil.v1.PooledHidden`.
#[derive(Debug, Clone, PartialEq)]
pub struct PooledRecord {
    /// The `hidden` frame's header, exactly as it crossed shared memory.
    pub header: HiddenHeader,
    pub roles: Vec<pb::RoleMean>,
    /// f32 bytes of the mean over every token (frames of several rows).
    pub all: Option<Vec<u8>>,
}

/// Decodes a message of a `hidden_pooled` channel.
pub fn decode_pooled(codec: &Codec, buf: &[u8]) -> Result<PooledRecord, PooledError> {
    let header = codec.decode_frame_header(Signal::Hidden, buf)?;
    let header: HiddenHeader = bytemuck::try_pod_read_unaligned(&header)
        .map_err(|_| PooledError::Decode("header size".into()))?;
    let msg = pb::PooledHidden::decode(buf).map_err(|e| PooledError::Decode(e.to_string()))?;
    Ok(PooledRecord {
        header,
        roles: msg.roles,
        all: msg.all.map(|t| t.data),
    })
}

/// The `hidden` frame that gives heads over `tokens` (None: every token) the row the live
/// sidecar pooled: its header, and its payload written to `out` (cleared first).
pub fn pooled_frame(
    rec: &PooledRecord,
    tokens: Option<[u32; 2]>,
    out: &mut Vec<u8>,
) -> Result<HiddenHeader, PooledError> {
    let mut h = rec.header;
    let n = h.n_tokens;
    let (range, row) = if n == 1 {
        // One row: the sidecar pools or checks it itself, as it did live.
        let r = rec.roles.iter().find(|r| r.role == "pooled");
        let row = r.and_then(|r| r.mean.as_ref()).ok_or(PooledError::NoRow)?;
        (None, ("pooled", row.data.as_slice()))
    } else {
        match tokens {
            None => {
                let all = rec.all.as_deref().ok_or(PooledError::NoAll)?;
                (Some([0, n]), ("all", all))
            }
            Some([a, b]) => {
                let r = rec
                    .roles
                    .iter()
                    .find(|r| (r.start, r.end) == (a, b))
                    .and_then(|r| Some((r.role.as_str(), r.mean.as_ref()?.data.as_slice())));
                let Some(row) = r else {
                    let roles: Vec<String> = rec
                        .roles
                        .iter()
                        .map(|r| format!("{} {}..{}", r.role, r.start, r.end))
                        .collect();
                    return Err(PooledError::NoRole {
                        a,
                        b,
                        roles: roles.join(", "),
                    });
                };
                (Some([a, b]), row)
            }
        }
    };
    let (role, data) = row;
    if data.len() != h.dim as usize * 4 {
        return Err(PooledError::Length {
            role: role.to_string(),
            found: data.len(),
            dim: h.dim,
        });
    }
    if let Some([a, b]) = range {
        h.n_tokens = 1;
        h.pooled = 1;
        h.pooled_range = TokenRange { start: a, end: b };
    }
    h.dtype = Dtype::F32.into();
    h.common.payload_len = data.len() as u64;
    out.clear();
    out.extend_from_slice(data);
    Ok(h)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::pool::mean_pool;
    use crate::logfile::encoders::encode_pooled;

    /// A bf16 frame of `n` rows × 8 whose tokens differ, with visual 1..4 and text 4..6.
    fn frame(n: u32) -> (HiddenHeader, Vec<u8>) {
        let dim = 8;
        let mut h = HiddenHeader {
            n_tokens: n,
            dim,
            dtype: Dtype::Bf16.into(),
            visual: TokenRange { start: 1, end: 4 },
            text: TokenRange { start: 4, end: 6 },
            ..Default::default()
        };
        let rows: Vec<u16> = (0..n * dim)
            .map(|i| half::bf16::from_f32(0.1 + (i as f32 * 0.37).sin()).to_bits())
            .collect();
        let payload: Vec<u8> = bytemuck::cast_slice(&rows).to_vec();
        h.common.payload_len = payload.len() as u64;
        (h, payload)
    }

    fn record(h: &HiddenHeader, payload: &[u8]) -> PooledRecord {
        let codec = Codec::new().expect("codec");
        let mut buf = Vec::new();
        let mut means = Vec::new();
        encode_pooled(
            &codec,
            h,
            bytemuck::bytes_of(h),
            payload,
            &mut means,
            &mut buf,
        )
        .expect("encode");
        decode_pooled(&codec, &buf).expect("decode")
    }

    fn pooled(payload: &[u8], n: usize, range: std::ops::Range<usize>) -> Vec<u8> {
        let mut out = vec![0f32; 8];
        mean_pool(payload, Dtype::Bf16, n, 8, range, &mut out).expect("pool");
        bytemuck::cast_slice(&out).to_vec()
    }

    /// The row a head gets is the sidecar's own pooling of the live frame, bit for bit.
    #[test]
    fn a_full_frame_gives_each_head_the_row_the_sidecar_pooled() {
        let (h, payload) = frame(7);
        let rec = record(&h, &payload);
        assert_eq!(rec.header, h, "the header comes back whole");
        let mut out = Vec::new();
        let f = pooled_frame(&rec, None, &mut out).expect("every token");
        assert_eq!(out, pooled(&payload, 7, 0..7));
        assert_eq!((f.n_tokens, f.pooled, f.dim), (1, 1, 8));
        assert_eq!((f.pooled_range.start, f.pooled_range.end), (0, 7));
        assert_eq!(f.dtype, u32::from(Dtype::F32));
        assert_eq!(f.common.payload_len, 32);
        let f = pooled_frame(&rec, Some([1, 4]), &mut out).expect("visual");
        assert_eq!(out, pooled(&payload, 7, 1..4));
        assert_eq!((f.pooled_range.start, f.pooled_range.end), (1, 4));
        let err = pooled_frame(&rec, Some([1, 6]), &mut out).expect_err("two roles");
        assert!(err.to_string().contains("visual 1..4, text 4..6"), "{err}");
    }

    /// A row the VLA pooled is handed over as it came (widened), header and range unchanged,
    /// so the sidecar accepts or refuses its range as it did live.
    #[test]
    fn a_pooled_frame_is_handed_over_as_it_came() {
        let (mut h, payload) = frame(1);
        h.pooled = 1;
        h.pooled_range = TokenRange { start: 0, end: 6 };
        let rec = record(&h, &payload);
        assert!(rec.all.is_none(), "one row has no separate mean");
        let mut out = Vec::new();
        for tokens in [None, Some([1, 4])] {
            let f = pooled_frame(&rec, tokens, &mut out).expect("row");
            assert_eq!(out, pooled(&payload, 1, 0..1));
            assert_eq!((f.n_tokens, f.pooled_range), (1, h.pooled_range));
            assert_eq!(f.dtype, u32::from(Dtype::F32));
        }
    }
}
