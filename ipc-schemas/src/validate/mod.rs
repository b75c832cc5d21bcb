//! Frame validation: one function per frame kind, header against payload.
//!
//! A receiver calls `validate_<kind>(header, payload, &limits, &expect)` before touching a
//! payload (the bytes `service::payload_bytes` gives, `Common::payload_len` of them). It checks,
//! in order: schema version, the payload length the common block states, source and `model_id` (VLA frames), integer
//! codes, dims (non-zero, within [`Limits`]), section offsets and lengths against the payload
//! (in bounds, aligned, no trailing bytes), and finiteness of every float the frame carries.
//! The first failure is returned as a [`FrameError`] whose [`FrameError::kind`] names the
//! reason for counters and logs; nothing here panics or allocates.

use crate::codes::*;
use crate::records::*;
use crate::vla::*;
use crate::{UnknownCode, SCHEMA_VERSION};

/// Upper bounds on dims; frames above them are rejected before any size arithmetic.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    pub max_layer: u32,
    pub max_tokens: u32,
    pub max_dim: u32,
    pub max_heads: u32,
    pub max_head_dim: u32,
    pub max_vis: u32,
    pub max_act: u32,
    pub max_chunk: u32,
    pub max_trace: u32,
    pub max_grid: u32,
    pub max_payload_bytes: u64,
}

impl Default for Limits {
    /// Room for OpenVLA (D 4096, 32 heads × 128) and π0 (D 2048, chunks of 50) with margin.
    fn default() -> Self {
        Limits {
            max_layer: 512,
            max_tokens: 8192,
            max_dim: 16384,
            max_heads: 128,
            max_head_dim: 512,
            max_vis: 4096,
            max_act: 1024,
            max_chunk: 1024,
            max_trace: 1024,
            max_grid: 4096,
            max_payload_bytes: 256 << 20,
        }
    }
}

/// What the receiver expects of a frame's identity.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Expect {
    /// The service's source; `None` for robot-wide services.
    pub source: Option<Source>,
    /// The loaded model's id; `None` accepts any (e.g. `vigil inspect`).
    pub model_id: Option<u64>,
}

/// Why a frame was rejected.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("schema version {got}, expected {expected}")]
    SchemaVersion { expected: u32, got: u32 },
    #[error("source code {got}, expected {expected}")]
    WrongSource { expected: u32, got: u32 },
    #[error("model_id {got:#018x}, expected {expected:#018x}")]
    ModelMismatch { expected: u64, got: u64 },
    #[error(transparent)]
    UnknownCode(#[from] UnknownCode),
    #[error("{field} is zero")]
    ZeroDim { field: &'static str },
    #[error("{field} = {value} exceeds the limit {limit}")]
    AboveLimit {
        field: &'static str,
        value: u64,
        limit: u64,
    },
    #[error("{field} = {value} is invalid: {why}")]
    Invalid {
        field: &'static str,
        value: u64,
        why: &'static str,
    },
    #[error("payload is {got} bytes, the header implies {expected}")]
    PayloadLength { expected: u64, got: u64 },
    #[error("section {section} at offset {offset} is not aligned to {align}")]
    Misaligned {
        section: &'static str,
        offset: u64,
        align: u64,
    },
    #[error("non-finite value in {section} at element {index}")]
    NonFinite { section: &'static str, index: usize },
}

impl FrameError {
    /// Stable snake-case name of the reason, for counters and logs.
    pub const fn kind(&self) -> &'static str {
        match self {
            FrameError::SchemaVersion { .. } => "schema_version",
            FrameError::WrongSource { .. } => "wrong_source",
            FrameError::ModelMismatch { .. } => "model_mismatch",
            FrameError::UnknownCode(_) => "unknown_code",
            FrameError::ZeroDim { .. } => "zero_dim",
            FrameError::AboveLimit { .. } => "above_limit",
            FrameError::Invalid { .. } => "invalid_field",
            FrameError::PayloadLength { .. } => "payload_length",
            FrameError::Misaligned { .. } => "misaligned",
            FrameError::NonFinite { .. } => "non_finite",
        }
    }

    /// The `Reason` bit a step judged on this frame carries.
    pub const fn reason(&self) -> u32 {
        match self {
            FrameError::ModelMismatch { .. } => Reason::MODEL_MISMATCH,
            _ => Reason::REJECTED_INPUT,
        }
    }
}

pub(crate) type R = Result<(), FrameError>;

pub(crate) fn identity(c: &Common, payload: &[u8], expect: &Expect, vla: bool) -> R {
    if c.schema_version != SCHEMA_VERSION {
        return Err(FrameError::SchemaVersion {
            expected: SCHEMA_VERSION,
            got: c.schema_version,
        });
    }
    // The receiving port trims the slice to `payload_len` only when the block count agrees
    // (`service::payload_bytes`), so any other length here means the header lied.
    if payload.len() as u64 != c.payload_len {
        return Err(FrameError::PayloadLength {
            expected: c.payload_len,
            got: payload.len() as u64,
        });
    }
    Source::try_from(c.source)?;
    if let Some(s) = expect.source {
        if vla && c.source != s as u32 {
            return Err(FrameError::WrongSource {
                expected: s as u32,
                got: c.source,
            });
        }
    }
    if vla {
        if let Some(m) = expect.model_id {
            if c.model_id != m {
                return Err(FrameError::ModelMismatch {
                    expected: m,
                    got: c.model_id,
                });
            }
        }
    }
    Ok(())
}

pub(crate) fn dim(field: &'static str, value: u32, limit: u32) -> Result<u64, FrameError> {
    if value == 0 {
        return Err(FrameError::ZeroDim { field });
    }
    if value > limit {
        return Err(FrameError::AboveLimit {
            field,
            value: value.into(),
            limit: limit.into(),
        });
    }
    Ok(value.into())
}

pub(crate) fn at_most(field: &'static str, value: u32, limit: u32) -> R {
    if value > limit {
        return Err(FrameError::AboveLimit {
            field,
            value: value.into(),
            limit: limit.into(),
        });
    }
    Ok(())
}

pub(crate) fn flag(field: &'static str, value: u32) -> Result<bool, FrameError> {
    match value {
        0 => Ok(false),
        1 => Ok(true),
        v => Err(FrameError::Invalid {
            field,
            value: v.into(),
            why: "must be 0 or 1",
        }),
    }
}

pub(crate) fn finite(section: &'static str, values: &[f32]) -> R {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(FrameError::NonFinite { section, index }),
        None => Ok(()),
    }
}

/// Finiteness of raw little-endian tensor bytes: an all-ones exponent is Inf or NaN.
pub(crate) fn finite_bytes(section: &'static str, dtype: Dtype, bytes: &[u8]) -> R {
    match first_non_finite(dtype, bytes) {
        Some(index) => Err(FrameError::NonFinite { section, index }),
        None => Ok(()),
    }
}

/// Finiteness of `rows` runs of `run` elements, run j starting at element `j · stride +
/// offset` of `bytes` (one head's rows of a [rows, heads, head_dim] tensor); the error names
/// the element's index in the whole tensor. The runs must lie inside `bytes`.
pub(crate) fn finite_runs(
    section: &'static str,
    dtype: Dtype,
    bytes: &[u8],
    (rows, stride, offset, run): (usize, usize, usize, usize),
) -> R {
    let size = dtype.size();
    for j in 0..rows {
        let first = j * stride + offset;
        let Some(part) = bytes.get(first * size..(first + run) * size) else {
            return Err(FrameError::NonFinite {
                section,
                index: first,
            });
        };
        if let Some(i) = first_non_finite(dtype, part) {
            return Err(FrameError::NonFinite {
                section,
                index: first + i,
            });
        }
    }
    Ok(())
}

/// Index of the first element whose exponent bits are all ones.
fn first_non_finite(dtype: Dtype, bytes: &[u8]) -> Option<usize> {
    match dtype {
        Dtype::F32 => first_special::<u32, 4>(bytes, |b| b & 0x7f80_0000 == 0x7f80_0000),
        Dtype::F16 => first_special::<u16, 2>(bytes, |b| b & 0x7c00 == 0x7c00),
        Dtype::Bf16 => first_special::<u16, 2>(bytes, |b| b & 0x7f80 == 0x7f80),
    }
}

/// Little-endian words of `N` bytes, tested 64 at a time with a branch-free OR that the
/// compiler vectorises (a plain `position` stops to branch on every element: 15× slower than
/// reading the bytes on 4 MB of keys); only a block that holds a match is searched again.
fn first_special<W, const N: usize>(bytes: &[u8], special: impl Fn(W) -> bool) -> Option<usize>
where
    W: bytemuck::Pod + FromLe<N>,
{
    const BLOCK: usize = 64;
    match bytemuck::try_cast_slice::<u8, W>(bytes) {
        Ok(words) if cfg!(target_endian = "little") => {
            let mut blocks = words.chunks_exact(BLOCK);
            for (i, b) in blocks.by_ref().enumerate() {
                if b.iter().fold(false, |any, &w| any | special(w)) {
                    return b.iter().position(|&w| special(w)).map(|p| i * BLOCK + p);
                }
            }
            let rest = blocks.remainder();
            let at = rest.iter().position(|&w| special(w));
            at.map(|p| words.len() - rest.len() + p)
        }
        // Unaligned (or big-endian): word by word.
        _ => bytes.chunks_exact(N).position(|b| special(W::from_le(b))),
    }
}

/// A word from its little-endian bytes.
trait FromLe<const N: usize> {
    fn from_le(b: &[u8]) -> Self;
}

impl FromLe<4> for u32 {
    fn from_le(b: &[u8]) -> u32 {
        u32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
}

impl FromLe<2> for u16 {
    fn from_le(b: &[u8]) -> u16 {
        u16::from_le_bytes([b[0], b[1]])
    }
}

/// Checks that the payload is exactly `expected` bytes.
pub(crate) fn exact_len(payload: &[u8], expected: u64) -> R {
    if payload.len() as u64 != expected {
        return Err(FrameError::PayloadLength {
            expected,
            got: payload.len() as u64,
        });
    }
    Ok(())
}

/// A section of a multi-part payload, checked by [`Sections`].
pub(crate) struct Section {
    pub(crate) name: &'static str,
    pub(crate) offset: u64,
    pub(crate) len: u64,
    pub(crate) expected_len: u64,
    pub(crate) align: u64,
}

/// Checks sections for expected length, alignment, bounds and overlap, and that together they
/// cover the payload exactly; returns the byte slice of each (in bounds once checked).
pub(crate) fn sections<const N: usize>(
    payload: &[u8],
    secs: [Section; N],
) -> Result<[&[u8]; N], FrameError> {
    let mut end_max = 0u64;
    let mut total = 0u64;
    for s in &secs {
        if s.len != s.expected_len {
            return Err(FrameError::Invalid {
                field: s.name,
                value: s.len,
                why: "section length does not match the dims",
            });
        }
        if s.offset % s.align != 0 {
            return Err(FrameError::Misaligned {
                section: s.name,
                offset: s.offset,
                align: s.align,
            });
        }
        let end = s.offset.checked_add(s.len).ok_or(FrameError::Invalid {
            field: s.name,
            value: s.offset,
            why: "offset overflows",
        })?;
        end_max = end_max.max(end);
        total += s.len;
    }
    for (i, a) in secs.iter().enumerate() {
        for b in secs.iter().skip(i + 1) {
            if a.len > 0 && b.len > 0 && a.offset < b.offset + b.len && b.offset < a.offset + a.len
            {
                return Err(FrameError::Invalid {
                    field: b.name,
                    value: b.offset,
                    why: "sections overlap",
                });
            }
        }
    }
    exact_len(payload, end_max)?;
    if total != end_max {
        return Err(FrameError::Invalid {
            field: "sections",
            value: total,
            why: "sections leave gaps",
        });
    }
    Ok(secs.map(|s| &payload[s.offset as usize..(s.offset + s.len) as usize]))
}

pub(crate) fn range(field: &'static str, r: &TokenRange, bound: u32) -> R {
    if r.start > r.end {
        return Err(FrameError::Invalid {
            field,
            value: r.start.into(),
            why: "start after end",
        });
    }
    at_most(field, r.end, bound)
}

pub(crate) fn pose(section: &'static str, p: &Pose) -> R {
    finite(section, &p.position)?;
    finite(section, &p.quat_xyzw)?;
    let n2: f32 = p.quat_xyzw.iter().map(|q| q * q).sum();
    if (n2 - 1.0).abs() > 1e-3 {
        return Err(FrameError::Invalid {
            field: section,
            value: (n2 * 1e6) as u64,
            why: "quaternion is not unit (value is |q|² × 1e6)",
        });
    }
    Ok(())
}

pub(crate) fn payload_limit(payload: &[u8], limits: &Limits) -> R {
    if payload.len() as u64 > limits.max_payload_bytes {
        return Err(FrameError::AboveLimit {
            field: "payload",
            value: payload.len() as u64,
            limit: limits.max_payload_bytes,
        });
    }
    Ok(())
}

mod records;
mod vla;

pub use records::*;
pub use vla::*;

/// Validates a frame given as raw header bytes (copied out, so any alignment is fine): for
/// tools such as `vigil inspect` that handle every signal alike.
pub fn validate_raw(
    signal: crate::Signal,
    header: &[u8],
    payload: &[u8],
    limits: &Limits,
    expect: &Expect,
) -> R {
    use crate::Signal as S;
    fn read<H: bytemuck::Pod>(header: &[u8]) -> Result<H, FrameError> {
        bytemuck::try_pod_read_unaligned(header).map_err(|_| FrameError::Invalid {
            field: "header",
            value: header.len() as u64,
            why: "header size does not match the signal",
        })
    }
    match signal {
        S::Hidden => validate_hidden(&read(header)?, payload, limits, expect).map(drop),
        S::KVis => validate_k_vis(&read(header)?, payload, limits, expect).map(drop),
        S::QAct => validate_q_act(&read(header)?, payload, limits, expect).map(drop),
        S::Action => validate_action(&read(header)?, payload, limits, expect).map(drop),
        S::Context => validate_context(&read(header)?, payload, limits, expect).map(drop),
        S::RobotState => validate_robot_state(&read(header)?, payload, expect),
        S::Episode => validate_episode(&read(header)?, payload, expect),
        S::Operator => validate_operator(&read(header)?, payload, expect),
        S::Monitor => validate_monitor(&read(header)?, payload, expect),
        S::AttentionMap => validate_attention_map(&read(header)?, payload, limits, expect),
        S::Command => validate_command(&read(header)?, payload, limits, expect),
        S::Decision => validate_decision(&read(header)?, payload, expect),
        S::Rerun => validate_rerun(&read(header)?, payload, expect),
        S::Stats => validate_stats(&read(header)?, payload, limits, expect),
        S::Truth => validate_truth(&read(header)?, payload, expect),
        S::Trace => validate_trace(&read(header)?, payload, limits, expect),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The plain definition: the first element whose exponent bits are all ones.
    fn reference(dtype: Dtype, bytes: &[u8]) -> Option<usize> {
        bytes.chunks_exact(dtype.size()).position(|b| match dtype {
            Dtype::F32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) & 0x7f80_0000 == 0x7f80_0000,
            Dtype::F16 => u16::from_le_bytes([b[0], b[1]]) & 0x7c00 == 0x7c00,
            Dtype::Bf16 => u16::from_le_bytes([b[0], b[1]]) & 0x7f80 == 0x7f80,
        })
    }

    fn special(dtype: Dtype, which: usize) -> Vec<u8> {
        match (dtype, which % 3) {
            (Dtype::F32, 0) => f32::NAN.to_le_bytes().to_vec(),
            (Dtype::F32, 1) => f32::INFINITY.to_le_bytes().to_vec(),
            (Dtype::F32, _) => f32::NEG_INFINITY.to_le_bytes().to_vec(),
            (Dtype::F16, 0) => 0x7e00u16.to_le_bytes().to_vec(),
            (Dtype::F16, 1) => 0x7c00u16.to_le_bytes().to_vec(),
            (Dtype::F16, _) => 0xfc00u16.to_le_bytes().to_vec(),
            (Dtype::Bf16, 0) => 0x7fc0u16.to_le_bytes().to_vec(),
            (Dtype::Bf16, 1) => 0x7f80u16.to_le_bytes().to_vec(),
            (Dtype::Bf16, _) => 0xff80u16.to_le_bytes().to_vec(),
        }
    }

    /// Largest finite values and a subnormal, which must not count.
    fn finite(dtype: Dtype, i: usize) -> Vec<u8> {
        match (dtype, i % 3) {
            (Dtype::F32, 0) => f32::MAX.to_le_bytes().to_vec(),
            (Dtype::F32, 1) => (-f32::MAX).to_le_bytes().to_vec(),
            (Dtype::F32, _) => f32::from_bits(1).to_le_bytes().to_vec(),
            (_, 0) => 0x7bffu16.to_le_bytes().to_vec(),
            (_, 1) => 0xfb7fu16.to_le_bytes().to_vec(),
            (_, _) => 0x0001u16.to_le_bytes().to_vec(),
        }
    }

    #[test]
    fn the_block_search_finds_the_first_non_finite_element_wherever_it_is() {
        for dtype in [Dtype::F32, Dtype::F16, Dtype::Bf16] {
            for n in [0usize, 1, 2, 63, 64, 65, 127, 128, 129, 300] {
                let clean: Vec<u8> = (0..n).flat_map(|i| finite(dtype, i)).collect();
                // Aligned (a Vec of u32 seen as bytes) and shifted by one byte: both paths.
                for shift in [0usize, 1] {
                    let mut words = vec![0u32; (clean.len() + 8) / 4 + 1];
                    let buf: &mut [u8] = bytemuck::cast_slice_mut(&mut words);
                    buf[shift..shift + clean.len()].copy_from_slice(&clean);
                    assert_eq!(
                        first_non_finite(dtype, &buf[shift..shift + clean.len()]),
                        None
                    );
                    for at in (0..n).step_by(1 + n / 40) {
                        for second in [None, Some(n - 1)] {
                            let s = dtype.size();
                            let bytes = &mut buf[shift..shift + clean.len()];
                            bytes.copy_from_slice(&clean);
                            bytes[at * s..(at + 1) * s].copy_from_slice(&special(dtype, at));
                            if let Some(j) = second {
                                bytes[j * s..(j + 1) * s].copy_from_slice(&special(dtype, j + 1));
                            }
                            let got = first_non_finite(dtype, bytes);
                            assert_eq!(got, reference(dtype, bytes), "{dtype:?} n {n} at {at}");
                            assert_eq!(got, Some(at), "{dtype:?} n {n} at {at} shift {shift}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn runs_check_only_their_elements_and_name_the_index_in_the_whole_tensor() {
        // [rows 5, heads 4, head_dim 6] f32, one NaN at row 3, head 2, element 1.
        let (rows, heads, hd) = (5, 4, 6);
        let mut t = vec![0.5f32; rows * heads * hd];
        let at = (3 * heads + 2) * hd + 1;
        t[at] = f32::NAN;
        let bytes: &[u8] = bytemuck::cast_slice(&t);
        for head in 0..heads {
            let got = finite_runs("k", Dtype::F32, bytes, (rows, heads * hd, head * hd, hd));
            match head {
                2 => assert!(
                    matches!(got, Err(FrameError::NonFinite { index, .. }) if index == at),
                    "{got:?}"
                ),
                _ => assert!(got.is_ok(), "head {head}: {got:?}"),
            }
        }
        // A run past the end is an error, not a panic.
        assert!(finite_runs("k", Dtype::F32, bytes, (rows + 1, heads * hd, 0, hd)).is_err());
    }
}
