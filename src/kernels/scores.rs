//! The score kernel S = scale · Q Kᵀ for a few query rows against many keys, with the keys
//! pre-transposed (head_dim × n_vis) so every step of the inner loop is a broadcast of one
//! query element times a contiguous run of keys; and the row softmax that folds each score row
//! into the attention map, with the vectorisable exp of [`super::fastmath`] and eight-lane
//! partial sums (so the reductions vectorise too).
//!
//! The loop is register-blocked (4 query rows × 16 keys of accumulators) and written so the
//! compiler vectorises it; it is compiled twice — for the baseline target and with AVX2 + FMA —
//! and the AVX2 build is chosen at run time when the CPU has it. Both builds compute the same
//! sums in the same order except that the FMA build fuses each multiply-add.

use super::fastmath;

const ROWS: usize = 4;
const LANES: usize = 8;
const COLS: usize = 16;

/// Why a score kernel could not run: the caller's buffers do not fit the shape it gave.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ScoresError {
    #[error("{what} holds {got} values, the shape needs at least {want}")]
    TooShort {
        what: &'static str,
        got: usize,
        want: usize,
    },
    #[error("the score row holds {row} values, the map {map}")]
    RowAndMap { row: usize, map: usize },
    #[error("the shape's sizes overflow")]
    Overflow,
}

fn at_least(what: &'static str, got: usize, want: Option<usize>) -> Result<(), ScoresError> {
    let want = want.ok_or(ScoresError::Overflow)?;
    if got < want {
        return Err(ScoresError::TooShort { what, got, want });
    }
    Ok(())
}

/// `out` (n_act × n_vis, row-major) = scale · Q Kᵀ, Q row a at `q[a · q_row ..][.. d]`,
/// `kt` = Kᵀ (d × n_vis, row-major). Buffers too short for the shape are an error: the shape
/// is the caller's, but the slices' bounds are checked here once, not in the inner loop.
#[allow(clippy::too_many_arguments)]
pub fn scale_q_kt(
    q: &[f32],
    q_row: usize,
    kt: &[f32],
    n_act: usize,
    d: usize,
    n_vis: usize,
    scale: f32,
    out: &mut [f32],
) -> Result<(), ScoresError> {
    let q_need = match n_act.checked_sub(1) {
        None => Some(0),
        Some(last) => last.checked_mul(q_row).and_then(|o| o.checked_add(d)),
    };
    at_least("q", q.len(), q_need)?;
    at_least("kt", kt.len(), d.checked_mul(n_vis))?;
    at_least("out", out.len(), n_act.checked_mul(n_vis))?;
    if n_act == 0 || n_vis == 0 {
        // Nothing to write: return before the loops, whose trip counts are the caller's.
        return Ok(());
    }
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above), the only requirement
            // of calling a function compiled with those target features.
            unsafe { scores_avx2(q, q_row, kt, n_act, d, n_vis, scale, out) };
            return Ok(());
        }
    }
    body::<false>(q, q_row, kt, n_act, d, n_vis, scale, out);
    Ok(())
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
fn scores_avx2(
    q: &[f32],
    q_row: usize,
    kt: &[f32],
    n_act: usize,
    d: usize,
    n_vis: usize,
    scale: f32,
    out: &mut [f32],
) {
    body::<true>(q, q_row, kt, n_act, d, n_vis, scale, out);
}

#[inline(always)]
fn madd<const FMA: bool>(acc: f32, a: f32, b: f32) -> f32 {
    if FMA {
        a.mul_add(b, acc)
    } else {
        acc + a * b
    }
}

/// One tile: R query rows × COLS keys, accumulated over the whole head dim in registers.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn tile<const R: usize, const FMA: bool>(
    q: &[f32],
    q_row: usize,
    kt: &[f32],
    a0: usize,
    j0: usize,
    d: usize,
    n_vis: usize,
    scale: f32,
    out: &mut [f32],
) {
    let qr: [&[f32]; R] = core::array::from_fn(|r| &q[(a0 + r) * q_row..(a0 + r) * q_row + d]);
    let mut acc = [[0f32; COLS]; R];
    for l in 0..d {
        let Ok(k) = <&[f32; COLS]>::try_from(&kt[l * n_vis + j0..l * n_vis + j0 + COLS]) else {
            unreachable!("a slice of COLS elements")
        };
        for r in 0..R {
            let qv = qr[r][l];
            for c in 0..COLS {
                acc[r][c] = madd::<FMA>(acc[r][c], qv, k[c]);
            }
        }
    }
    for (r, acc_r) in acc.iter().enumerate() {
        let o = &mut out[(a0 + r) * n_vis + j0..(a0 + r) * n_vis + j0 + COLS];
        for (o, &v) in o.iter_mut().zip(acc_r) {
            *o = v * scale;
        }
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn body<const FMA: bool>(
    q: &[f32],
    q_row: usize,
    kt: &[f32],
    n_act: usize,
    d: usize,
    n_vis: usize,
    scale: f32,
    out: &mut [f32],
) {
    // Key tiles outermost: one tile's d × COLS block of Kᵀ stays in L1 while every query row
    // passes over it.
    let full = n_vis - n_vis % COLS;
    for j0 in (0..full).step_by(COLS) {
        let mut a0 = 0;
        while a0 < n_act {
            match n_act - a0 {
                1 => tile::<1, FMA>(q, q_row, kt, a0, j0, d, n_vis, scale, out),
                2 => tile::<2, FMA>(q, q_row, kt, a0, j0, d, n_vis, scale, out),
                3 => tile::<3, FMA>(q, q_row, kt, a0, j0, d, n_vis, scale, out),
                _ => tile::<ROWS, FMA>(q, q_row, kt, a0, j0, d, n_vis, scale, out),
            }
            a0 += ROWS;
        }
    }
    // The last keys when n_vis is not a multiple of COLS.
    for a in 0..n_act {
        let qa = &q[a * q_row..a * q_row + d];
        for j in full..n_vis {
            let mut acc = 0f32;
            for (l, &qv) in qa.iter().enumerate() {
                acc = madd::<FMA>(acc, qv, kt[l * n_vis + j]);
            }
            out[a * n_vis + j] = acc * scale;
        }
    }
}

/// Softmax of one score row, folded into the map: `map += weight · softmax(row)`. With the
/// row's log-sum-exp ℓ over the full key set, returns Σ_j exp(s_j − ℓ) (this row's vision
/// share), else 0. Overwrites `row`. A row and map of different lengths are an error.
pub fn softmax_accumulate(
    row: &mut [f32],
    weight: f32,
    lse: Option<f32>,
    map: &mut [f32],
) -> Result<f32, ScoresError> {
    if row.len() != map.len() {
        return Err(ScoresError::RowAndMap {
            row: row.len(),
            map: map.len(),
        });
    }
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above), the only requirement
            // of calling a function compiled with those target features.
            return Ok(unsafe { softmax_avx2(row, weight, lse, map) });
        }
    }
    Ok(softmax_body(row, weight, lse, map))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn softmax_avx2(row: &mut [f32], weight: f32, lse: Option<f32>, map: &mut [f32]) -> f32 {
    softmax_body(row, weight, lse, map)
}

/// reduce(map(v)) over `values` in eight independent lanes, then across the lanes.
#[inline(always)]
fn lanes(
    values: &[f32],
    init: f32,
    map: impl Fn(f32) -> f32,
    reduce: impl Fn(f32, f32) -> f32,
) -> f32 {
    let mut acc = [init; LANES];
    let mut chunks = values.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            acc[i] = reduce(acc[i], map(c[i]));
        }
    }
    let tail = chunks
        .remainder()
        .iter()
        .fold(init, |a, &v| reduce(a, map(v)));
    acc.iter().fold(tail, |a, &v| reduce(a, v))
}

#[inline(always)]
fn softmax_body(row: &mut [f32], weight: f32, lse: Option<f32>, map: &mut [f32]) -> f32 {
    let share = match lse {
        Some(l) => lanes(row, 0.0, |s| fastmath::exp(s - l), |a, b| a + b),
        None => 0.0,
    };
    let max = lanes(row, f32::NEG_INFINITY, |s| s, f32::max);
    row.iter_mut().for_each(|s| *s = fastmath::exp(*s - max));
    let w = weight / lanes(row, 0.0, |p| p, |a, b| a + b);
    map.iter_mut()
        .zip(row.iter())
        .for_each(|(m, &p)| *m += p * w);
    share
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The baseline bodies (CPUs without AVX2 and FMA, and other architectures) against the
    /// dispatched ones: the softmax gives the same bits (it has no fused operation), the
    /// scores agree to rounding (the baseline multiplies and adds, FMA rounds once).
    #[test]
    fn the_baseline_paths_agree_with_the_dispatched_ones() {
        let (n_act, d, n_vis, q_row) = (5, 72, 43, 80);
        let f = |i: usize, m: usize| ((i * 7919) % m) as f32 / m as f32 - 0.5;
        let q: Vec<f32> = (0..(n_act - 1) * q_row + d).map(|i| f(i, 1009)).collect();
        let kt: Vec<f32> = (0..d * n_vis).map(|i| f(i, 2003)).collect();
        let mut portable = vec![0f32; n_act * n_vis];
        body::<false>(&q, q_row, &kt, n_act, d, n_vis, 0.125, &mut portable);
        let mut dispatched = vec![0f32; n_act * n_vis];
        scale_q_kt(&q, q_row, &kt, n_act, d, n_vis, 0.125, &mut dispatched).expect("shape");
        for (p, g) in portable.iter().zip(&dispatched) {
            assert!((p - g).abs() <= 1e-6 * (1.0 + g.abs()), "{p} vs {g}");
        }
        let (mut row_a, mut row_b) = (dispatched.clone(), dispatched.clone());
        let (mut map_a, mut map_b) = (vec![0.1f32; n_vis], vec![0.1f32; n_vis]);
        for a in 0..n_act {
            let row = a * n_vis..(a + 1) * n_vis;
            let s_a = softmax_body(&mut row_a[row.clone()], 0.2, Some(1.5), &mut map_a);
            let s_b =
                softmax_accumulate(&mut row_b[row], 0.2, Some(1.5), &mut map_b).expect("lengths");
            assert_eq!(s_a.to_bits(), s_b.to_bits());
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&map_a), bits(&map_b));
    }
}
