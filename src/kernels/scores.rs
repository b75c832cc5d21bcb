//! The score kernel S = scale · Q Kᵀ for a few query rows against many keys, with the keys
//! pre-transposed (head_dim × n_vis) so every step of the inner loop is a broadcast of one
//! query element times a contiguous run of keys.
//!
//! The loop is register-blocked (4 query rows × 16 keys of accumulators) and written so the
//! compiler vectorises it; it is compiled twice — for the baseline target and with AVX2 + FMA —
//! and the AVX2 build is chosen at run time when the CPU has it. Both builds compute the same
//! sums in the same order except that the FMA build fuses each multiply-add.

const ROWS: usize = 4;
const COLS: usize = 16;

/// `out` (n_act × n_vis, row-major) = scale · Q Kᵀ, Q row a at `q[a · q_row ..][.. d]`,
/// `kt` = Kᵀ (d × n_vis, row-major). Panics only if the caller's shapes are inconsistent.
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
) {
    assert!(
        n_act == 0 || (n_act - 1) * q_row + d <= q.len(),
        "q too short"
    );
    assert!(
        kt.len() >= d * n_vis && out.len() >= n_act * n_vis,
        "kt or out too short"
    );
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above), the only requirement
            // of calling a function compiled with those target features.
            unsafe { scores_avx2(q, q_row, kt, n_act, d, n_vis, scale, out) };
            return;
        }
    }
    body::<false>(q, q_row, kt, n_act, d, n_vis, scale, out);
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
    let mut a0 = 0;
    while a0 < n_act {
        let rows = (n_act - a0).min(ROWS);
        let mut j0 = 0;
        while j0 < n_vis {
            let cols = (n_vis - j0).min(COLS);
            let mut acc = [[0f32; COLS]; ROWS];
            if rows == ROWS && cols == COLS {
                let qr: [&[f32]; ROWS] =
                    core::array::from_fn(|r| &q[(a0 + r) * q_row..(a0 + r) * q_row + d]);
                for l in 0..d {
                    let Ok(k) =
                        <&[f32; COLS]>::try_from(&kt[l * n_vis + j0..l * n_vis + j0 + COLS])
                    else {
                        unreachable!("a slice of COLS elements")
                    };
                    for r in 0..ROWS {
                        let qv = qr[r][l];
                        for c in 0..COLS {
                            acc[r][c] = madd::<FMA>(acc[r][c], qv, k[c]);
                        }
                    }
                }
            } else {
                for r in 0..rows {
                    let qa = &q[(a0 + r) * q_row..(a0 + r) * q_row + d];
                    for (l, &qv) in qa.iter().enumerate() {
                        let k = &kt[l * n_vis + j0..l * n_vis + j0 + cols];
                        for c in 0..cols {
                            acc[r][c] = madd::<FMA>(acc[r][c], qv, k[c]);
                        }
                    }
                }
            }
            for (r, acc_r) in acc.iter().enumerate().take(rows) {
                let o = &mut out[(a0 + r) * n_vis + j0..(a0 + r) * n_vis + j0 + cols];
                for (o, &v) in o.iter_mut().zip(acc_r) {
                    *o = v * scale;
                }
            }
            j0 += COLS;
        }
        a0 += ROWS;
    }
}
