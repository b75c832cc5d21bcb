//! Targeted action-to-vision attention (docs/MONITORS.md §2): only the sub-matrix of emitting
//! action queries × visual keys is built.
//!
//! Keys are rotated and transposed once when `k_vis` arrives ([`transpose_keys`]: per KV head a
//! head_dim × n_vis block), so the critical path is the queries only. For each selected query
//! head h (with GQA/MQA it reads KV head h / (n_heads / n_kv_heads)):
//! S = scale · Q_h K_kvᵀ  (n_act × n_vis, the register-blocked kernel of [`super::scores`]),
//! A = row-softmax of S over the visual keys, and M += A / (n_selected · n_act), so M is the
//! mean over heads (or the one selected head) and emitting queries, summing to 1. When the VLA
//! gives the log-sum-exp ℓ over its full key set, the true weights exp(s − ℓ) are also summed
//! over the visual keys: their mean over (query, head) is the vision share of the attention.
//! M is laid out like K's rows: camera blocks, each a row-major patch grid.

use ipc_schemas::{Dtype, RopeStyle};

use super::convert::{to_f32, ConvertError};
use super::rope::{RopeError, RopeTable};
use super::scores;

/// Largest head_dim [`prepare_keys`] handles (its tile lives on the stack).
pub const MAX_HEAD_DIM: usize = 512;

/// Which heads to average.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Heads {
    Mean,
    One(usize),
}

/// Shape of one step's attention inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    pub n_act: usize,
    pub n_heads: usize,
    pub n_kv_heads: usize,
    pub head_dim: usize,
    pub n_vis: usize,
}

/// Why attention could not be computed.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum AttentionError {
    #[error("n_heads {n_heads} is not a positive multiple of n_kv_heads {n_kv_heads}")]
    Groups { n_heads: usize, n_kv_heads: usize },
    #[error("{what} holds {got} values, the shape needs {want}")]
    Size {
        what: &'static str,
        got: usize,
        want: usize,
    },
    #[error("head {head} does not exist ({n_heads} heads)")]
    Head { head: usize, n_heads: usize },
    #[error("scratch holds {got} scores, the shape needs {want}")]
    Scratch { got: usize, want: usize },
    #[error(transparent)]
    Scores(#[from] scores::ScoresError),
    #[error("the size of {what} overflows")]
    Overflow { what: &'static str },
}

/// Preallocated scores for the largest shape a sidecar serves.
#[derive(Clone, Debug)]
pub struct Scratch {
    scores: Vec<f32>,
}

impl Scratch {
    pub fn new(max_act: usize, max_vis: usize) -> Self {
        Scratch {
            scores: vec![0.0; max_act * max_vis],
        }
    }
}

/// The number of elements of a buffer of `dims`: dims come from frames, so their product is
/// checked rather than trusted not to overflow.
fn elems(what: &'static str, dims: &[usize]) -> Result<usize, AttentionError> {
    dims.iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .ok_or(AttentionError::Overflow { what })
}

fn size(what: &'static str, got: usize, want: usize) -> Result<(), AttentionError> {
    if got == want {
        Ok(())
    } else {
        Err(AttentionError::Size { what, got, want })
    }
}

/// Transposes rotated K [n_vis, n_kv_heads, head_dim] into `kt` [n_kv_heads, head_dim, n_vis].
pub fn transpose_keys(shape: Shape, k: &[f32], kt: &mut [f32]) -> Result<(), AttentionError> {
    let Shape {
        n_kv_heads,
        head_dim: d,
        n_vis,
        ..
    } = shape;
    let n = elems("k", &[n_vis, n_kv_heads, d])?;
    size("k", k.len(), n)?;
    size("kt", kt.len(), n)?;
    if n == 0 {
        // Nothing to move; the loops below would still count n_kv_heads.
        return Ok(());
    }
    // Blocks of 16 head-dim rows: each key row is read in contiguous runs and the 16 output
    // rows it writes stay in cache as j advances.
    const B: usize = 16;
    for kv in 0..n_kv_heads {
        let block = &mut kt[kv * d * n_vis..(kv + 1) * d * n_vis];
        for l0 in (0..d).step_by(B) {
            let l1 = (l0 + B).min(d);
            for j in 0..n_vis {
                let src = &k[(j * n_kv_heads + kv) * d + l0..(j * n_kv_heads + kv) * d + l1];
                for (i, &x) in src.iter().enumerate() {
                    block[(l0 + i) * n_vis + j] = x;
                }
            }
        }
    }
    Ok(())
}

/// Why keys could not be prepared.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PrepareError {
    #[error(transparent)]
    Shape(#[from] AttentionError),
    #[error(transparent)]
    Convert(#[from] ConvertError),
    #[error(transparent)]
    Rope(#[from] RopeError),
    #[error("head_dim {0} exceeds {MAX_HEAD_DIM}")]
    HeadDim(usize),
}

/// What `k_vis` arrival does, in one pass: widen raw K [n_vis, n_kv_heads, head_dim] of `dtype` to
/// f32, rotate each key at its position (unless `rope` is None: already rotated), and write it
/// transposed into `kt` [n_kv_heads, head_dim, n_vis], sixteen keys at a time. Only the KV heads
/// that `heads` reads are prepared (one, once a head is selected); the rest of `kt` is left as it
/// was. With one head selected, `kt` may instead hold just that head's KV block [head_dim, n_vis]
/// (see [`one_head`]). Compiled for the baseline target and with AVX2 + FMA, chosen at run time.
pub fn prepare_keys(
    shape: Shape,
    heads: Heads,
    k: &[u8],
    dtype: Dtype,
    positions: &[i32],
    rope: Option<(&RopeTable, RopeStyle)>,
    kt: &mut [f32],
) -> Result<(), PrepareError> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above), the only requirement
            // of calling a function compiled with those target features.
            return unsafe { prepare_keys_avx2(shape, heads, k, dtype, positions, rope, kt) };
        }
    }
    prepare_keys_body::<false>(shape, heads, k, dtype, positions, rope, kt)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn prepare_keys_avx2(
    shape: Shape,
    heads: Heads,
    k: &[u8],
    dtype: Dtype,
    positions: &[i32],
    rope: Option<(&RopeTable, RopeStyle)>,
    kt: &mut [f32],
) -> Result<(), PrepareError> {
    prepare_keys_body::<true>(shape, heads, k, dtype, positions, rope, kt)
}

/// `AVX2`: compiled into [`prepare_keys_avx2`] only, so the CPU has AVX2 when it is true.
#[inline(always)]
fn prepare_keys_body<const AVX2: bool>(
    shape: Shape,
    heads: Heads,
    k: &[u8],
    dtype: Dtype,
    positions: &[i32],
    rope: Option<(&RopeTable, RopeStyle)>,
    kt: &mut [f32],
) -> Result<(), PrepareError> {
    const J: usize = 16;
    let Shape {
        n_heads,
        n_kv_heads,
        head_dim: d,
        n_vis,
        ..
    } = shape;
    if n_kv_heads == 0 || n_heads % n_kv_heads != 0 {
        return Err(AttentionError::Groups {
            n_heads,
            n_kv_heads,
        }
        .into());
    }
    let kv_heads = match heads {
        Heads::Mean => 0..n_kv_heads,
        Heads::One(h) if h < n_heads => h / (n_heads / n_kv_heads)..h / (n_heads / n_kv_heads) + 1,
        Heads::One(head) => return Err(AttentionError::Head { head, n_heads }.into()),
    };
    if d > MAX_HEAD_DIM {
        return Err(PrepareError::HeadDim(d));
    }
    let es = dtype.size();
    let n = elems("kt", &[n_vis, n_kv_heads, d])?;
    size("k", k.len(), elems("k", &[n, es])?)?;
    // One head's KV block alone ([head_dim, n_vis], at the start of `kt`): what a sidecar keeps
    // per attempt, a thirty-second of OpenVLA's full key set.
    let compact = matches!(heads, Heads::One(_)) && kt.len() == d * n_vis;
    if !compact {
        size("kt", kt.len(), n)?;
    }
    size("positions", positions.len(), n_vis)?;
    if n == 0 {
        // Nothing to prepare; the loops below would still count the KV heads.
        return Ok(());
    }
    let mut tile = [0f32; J * MAX_HEAD_DIM];
    for j0 in (0..n_vis).step_by(J) {
        let jn = J.min(n_vis - j0);
        for kv in kv_heads.clone() {
            for jj in 0..jn {
                let j = j0 + jj;
                let at = (j * n_kv_heads + kv) * d * es;
                let head = &mut tile[jj * d..(jj + 1) * d];
                to_f32(&k[at..at + d * es], dtype, head)?;
                if let Some((table, style)) = rope {
                    table.rotate_head(head, positions[j], style)?;
                }
            }
            let at = if compact { 0 } else { kv * d * n_vis };
            let block = &mut kt[at..at + d * n_vis];
            // The tile's first dims whole 8 × 8 squares at a time (a strided gather per value
            // was most of the kernel's time), the rest one value at a time.
            #[cfg(target_arch = "x86_64")]
            let l0 = if AVX2 && jn == J {
                // SAFETY: `AVX2` is true only inside `prepare_keys_avx2`, which runs after the
                // CPU was found to support AVX2.
                unsafe { untile_avx2(&tile, d, block, n_vis, j0) }
            } else {
                0
            };
            #[cfg(not(target_arch = "x86_64"))]
            let l0 = 0;
            for l in l0..d {
                let dst = &mut block[l * n_vis + j0..l * n_vis + j0 + jn];
                for (jj, o) in dst.iter_mut().enumerate() {
                    *o = tile[jj * d + l];
                }
            }
        }
    }
    Ok(())
}

/// Writes a full tile's (sixteen keys') dims 0..8⌊d/8⌋ into their rows of `block` (row l holds
/// dim l of every key; the tile's keys go to columns j0..j0 + 16) with 8 × 8 register
/// transposes; returns the first dim it left. The same values land where the scalar loop puts
/// them, so both paths give the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn untile_avx2(
    tile: &[f32; 16 * MAX_HEAD_DIM],
    d: usize,
    block: &mut [f32],
    n_vis: usize,
    j0: usize,
) -> usize {
    use std::arch::x86_64::{
        __m256, _mm256_permute2f128_ps as lanes, _mm256_shuffle_ps as shuffle,
        _mm256_unpackhi_ps as hi, _mm256_unpacklo_ps as lo,
    };
    let load = |at: usize| -> __m256 {
        let v: [f32; 8] = tile[at..at + 8].try_into().unwrap_or([0.0; 8]);
        bytemuck::cast(v)
    };
    let whole = d - d % 8;
    for l0 in (0..whole).step_by(8) {
        for j8 in [0, 8] {
            let r: [__m256; 8] = std::array::from_fn(|i| load((j8 + i) * d + l0));
            let t = [
                lo(r[0], r[1]),
                hi(r[0], r[1]),
                lo(r[2], r[3]),
                hi(r[2], r[3]),
                lo(r[4], r[5]),
                hi(r[4], r[5]),
                lo(r[6], r[7]),
                hi(r[6], r[7]),
            ];
            let u = [
                shuffle::<0x44>(t[0], t[2]),
                shuffle::<0xEE>(t[0], t[2]),
                shuffle::<0x44>(t[1], t[3]),
                shuffle::<0xEE>(t[1], t[3]),
                shuffle::<0x44>(t[4], t[6]),
                shuffle::<0xEE>(t[4], t[6]),
                shuffle::<0x44>(t[5], t[7]),
                shuffle::<0xEE>(t[5], t[7]),
            ];
            // Column c of the 8 × 8 square: dim l0 + c of keys j8..j8 + 8.
            let cols = [
                lanes::<0x20>(u[0], u[4]),
                lanes::<0x20>(u[1], u[5]),
                lanes::<0x20>(u[2], u[6]),
                lanes::<0x20>(u[3], u[7]),
                lanes::<0x31>(u[0], u[4]),
                lanes::<0x31>(u[1], u[5]),
                lanes::<0x31>(u[2], u[6]),
                lanes::<0x31>(u[3], u[7]),
            ];
            for (c, col) in cols.into_iter().enumerate() {
                let at = (l0 + c) * n_vis + j0 + j8;
                block[at..at + 8].copy_from_slice(&bytemuck::cast::<__m256, [f32; 8]>(col));
            }
        }
    }
    whole
}

/// One step's attention inputs: rotated Q [n_act, n_heads, head_dim], rotated keys transposed
/// by [`transpose_keys`] [n_kv_heads, head_dim, n_vis], and optionally the log-sum-exp
/// ℓ [n_act, n_heads].
#[derive(Clone, Copy, Debug)]
pub struct Inputs<'a> {
    pub shape: Shape,
    pub q: &'a [f32],
    pub kt: &'a [f32],
    pub scale: f32,
    pub heads: Heads,
    pub lse: Option<&'a [f32]>,
}

/// Computes M (`map`, n_vis values); returns the vision share when the log-sum-exp is given.
pub fn targeted_attention(
    inputs: &Inputs<'_>,
    scratch: &mut Scratch,
    map: &mut [f32],
) -> Result<Option<f32>, AttentionError> {
    let Inputs {
        shape,
        q,
        kt,
        scale,
        heads,
        lse,
    } = *inputs;
    let Shape {
        n_act,
        n_heads,
        n_kv_heads,
        head_dim: d,
        n_vis,
    } = shape;
    if n_kv_heads == 0 || n_heads == 0 || n_heads % n_kv_heads != 0 {
        return Err(AttentionError::Groups {
            n_heads,
            n_kv_heads,
        });
    }
    size("q", q.len(), elems("q", &[n_act, n_heads, d])?)?;
    size("kt", kt.len(), elems("kt", &[n_vis, n_kv_heads, d])?)?;
    size("map", map.len(), n_vis)?;
    if let Some(l) = lse {
        size("lse", l.len(), elems("lse", &[n_act, n_heads])?)?;
    }
    if n_act == 0 || n_vis == 0 || d == 0 {
        return Err(AttentionError::Size {
            what: "shape",
            got: 0,
            want: 1,
        });
    }
    let need = elems("scores", &[n_act, n_vis])?;
    if scratch.scores.len() < need {
        return Err(AttentionError::Scratch {
            got: scratch.scores.len(),
            want: need,
        });
    }
    let selected = match heads {
        Heads::Mean => 0..n_heads,
        Heads::One(h) if h < n_heads => h..h + 1,
        Heads::One(head) => return Err(AttentionError::Head { head, n_heads }),
    };
    let group = n_heads / n_kv_heads;
    let weight = 1.0 / (selected.len() * n_act) as f32;
    let scores = &mut scratch.scores[..need];
    map.fill(0.0);
    let mut share = 0f64;
    for h in selected.clone() {
        let kv = h / group;
        let block = &kt[kv * d * n_vis..(kv + 1) * d * n_vis];
        scores::scale_q_kt(
            &q[h * d..],
            n_heads * d,
            block,
            n_act,
            d,
            n_vis,
            scale,
            scores,
        )?;
        for (a, row) in scores.chunks_exact_mut(n_vis).enumerate() {
            let l = lse.map(|l| l[a * n_heads + h]);
            share += f64::from(scores::softmax_accumulate(row, weight, l, map)?);
        }
    }
    Ok(lse.map(|_| (share / (selected.len() * n_act) as f64) as f32))
}

/// The shape [`targeted_attention`] sees for one selected query head of `shape` when the
/// caller kept only that head: its queries [n_act, head_dim], its KV block prepared compact by
/// [`prepare_keys`] and its log-sum-exp [n_act]; pass `Heads::One(0)`.
pub fn one_head(shape: Shape) -> Shape {
    Shape {
        n_heads: 1,
        n_kv_heads: 1,
        ..shape
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type Prepare = fn(
        Shape,
        Heads,
        &[u8],
        Dtype,
        &[i32],
        Option<(&RopeTable, RopeStyle)>,
        &mut [f32],
    ) -> Result<(), PrepareError>;

    /// A CPU without AVX2 and FMA (or not x86) runs the baseline body: it gives the bits the
    /// dispatched one gives here, so a verdict does not depend on the machine's SIMD level.
    #[test]
    fn keys_are_the_same_bits_on_every_path() {
        let (d, n_kv, n_vis) = (136, 2, 37);
        let shape = Shape {
            n_act: 1,
            n_heads: 4,
            n_kv_heads: n_kv,
            head_dim: d,
            n_vis,
        };
        let k: Vec<u8> = (0..n_vis * n_kv * d)
            .flat_map(|i| {
                let v = ((i * 7919) % 2003) as f32 / 501.0 - 2.0;
                half::bf16::from_f32(v).to_bits().to_le_bytes()
            })
            .collect();
        let positions: Vec<i32> = (0..n_vis as i32).map(|j| 2 * j + 5).collect();
        let table = RopeTable::new(d, 10_000.0, 128).expect("table");
        for (heads, style) in [
            (Heads::Mean, RopeStyle::HalfSplit),
            (Heads::One(3), RopeStyle::Interleaved),
        ] {
            let rope = Some((&table, style));
            let run = |prepare: Prepare| {
                let mut kt = vec![0f32; n_kv * d * n_vis];
                prepare(shape, heads, &k, Dtype::Bf16, &positions, rope, &mut kt).expect("keys");
                kt.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
            };
            assert_eq!(
                run(prepare_keys_body::<false>),
                run(prepare_keys),
                "{heads:?}"
            );
        }
    }
}
