//! Element conversion of raw little-endian tensor bytes (f32, f16, bf16) to f32.
//!
//! Payloads are 64-byte aligned, so f32 rows are read in place; bf16 is the upper half of an f32
//! and widens with a shift; f16 widens with a branch-free bit trick (below) that the compiler
//! vectorises, exact for every value.

use ipc_schemas::Dtype;

/// binary16 → binary32: move exponent and mantissa into place, rescale by 2¹¹² (which also
/// makes subnormals exact), restore the all-ones exponent of Inf/NaN, then the sign.
#[inline(always)]
fn f16_to_f32(bits: u16) -> f32 {
    let h = u32::from(bits);
    let magnitude = f32::from_bits((h & 0x7fff) << 13) * f32::from_bits(0x7780_0000);
    let special = if h & 0x7c00 == 0x7c00 { 0x7f80_0000 } else { 0 };
    f32::from_bits(magnitude.to_bits() | special | ((h & 0x8000) << 16))
}

#[inline(always)]
fn bf16_to_f32(bits: u16) -> f32 {
    f32::from_bits(u32::from(bits) << 16)
}

/// Why a conversion could not run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    #[error("{got} bytes of {dtype} cannot fill {want} f32 values")]
    Size {
        dtype: Dtype,
        got: usize,
        want: usize,
    },
}

/// Converts `bytes` (exactly `out.len()` elements of `dtype`) into `out`.
#[inline(always)]
pub fn to_f32(bytes: &[u8], dtype: Dtype, out: &mut [f32]) -> Result<(), ConvertError> {
    if bytes.len() != out.len() * dtype.size() {
        return Err(ConvertError::Size {
            dtype,
            got: bytes.len(),
            want: out.len(),
        });
    }
    match dtype {
        Dtype::F32 => match bytemuck::try_cast_slice::<u8, f32>(bytes) {
            Ok(src) => out.copy_from_slice(src),
            Err(_) => {
                for (o, b) in out.iter_mut().zip(bytes.chunks_exact(4)) {
                    *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
            }
        },
        Dtype::F16 => {
            for (o, b) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                *o = f16_to_f32(u16::from_le_bytes([b[0], b[1]]));
            }
        }
        Dtype::Bf16 => {
            for (o, b) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                *o = bf16_to_f32(u16::from_le_bytes([b[0], b[1]]));
            }
        }
    }
    Ok(())
}

/// Adds every row of `bytes` — whole rows of `acc.len()` elements of `dtype` — to `acc`.
/// Four rows go per pass over `acc`, and the loop is compiled for the baseline target and with
/// AVX2, chosen at run time.
pub fn accumulate_rows(bytes: &[u8], dtype: Dtype, acc: &mut [f32]) -> Result<(), ConvertError> {
    let row = acc.len() * dtype.size();
    if row == 0 || !bytes.len().is_multiple_of(row) {
        return Err(ConvertError::Size {
            dtype,
            got: bytes.len(),
            want: acc.len(),
        });
    }
    #[cfg(target_arch = "x86_64")]
    {
        if dtype == Dtype::F16
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("f16c")
        {
            if let Ok(src) = bytemuck::try_cast_slice::<u8, u16>(bytes) {
                // SAFETY: the CPU supports AVX2 and F16C (checked just above), the only
                // requirement of calling a function compiled with those target features.
                unsafe { accumulate_f16_f16c(src, acc) };
                return Ok(());
            }
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above), the only requirement of
            // calling a function compiled with that target feature.
            unsafe { accumulate_avx2(bytes, dtype, acc) };
            return Ok(());
        }
    }
    accumulate_body(bytes, dtype, acc);
    Ok(())
}

/// f16 rows summed with F16C's `vcvtph2ps` (eight halves widened per instruction; the portable
/// widening is a dozen bit operations per value), four rows per pass and in the same order of
/// additions as [`sum_rows`], so both paths give the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,f16c")]
fn accumulate_f16_f16c(src: &[u16], acc: &mut [f32]) {
    use std::arch::x86_64::{__m256, _mm256_add_ps, _mm256_cvtph_ps};
    let dim = acc.len();
    let widen = |x: &[u16; 8]| -> __m256 { _mm256_cvtph_ps(bytemuck::cast(*x)) };
    let mut quads = src.chunks_exact(4 * dim);
    for q in &mut quads {
        let rows: [&[u16]; 4] = std::array::from_fn(|i| &q[i * dim..(i + 1) * dim]);
        let (a8, a_tail) = acc.as_chunks_mut::<8>();
        let r8 = rows.map(|r| r.as_chunks::<8>().0);
        for (i, a) in a8.iter_mut().enumerate() {
            let pair01 = _mm256_add_ps(widen(&r8[0][i]), widen(&r8[1][i]));
            let pair23 = _mm256_add_ps(widen(&r8[2][i]), widen(&r8[3][i]));
            let sum = _mm256_add_ps(pair01, pair23);
            *a = bytemuck::cast(_mm256_add_ps(bytemuck::cast(*a), sum));
        }
        let done = a8.len() * 8;
        for (k, a) in a_tail.iter_mut().enumerate() {
            let x = |r: usize| f16_to_f32(rows[r][done + k]);
            *a += (x(0) + x(1)) + (x(2) + x(3));
        }
    }
    for r in quads.remainder().chunks_exact(dim) {
        let (a8, a_tail) = acc.as_chunks_mut::<8>();
        let (r8, r_tail) = r.as_chunks::<8>();
        for (a, x) in a8.iter_mut().zip(r8) {
            *a = bytemuck::cast(_mm256_add_ps(bytemuck::cast(*a), widen(x)));
        }
        for (a, &x) in a_tail.iter_mut().zip(r_tail) {
            *a += f16_to_f32(x);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn accumulate_avx2(bytes: &[u8], dtype: Dtype, acc: &mut [f32]) {
    accumulate_body(bytes, dtype, acc);
}

#[inline(always)]
fn sum_rows<T: Copy>(src: &[T], acc: &mut [f32], widen: impl Fn(T) -> f32) {
    let dim = acc.len();
    let mut quads = src.chunks_exact(4 * dim);
    for q in &mut quads {
        let (r0, rest) = q.split_at(dim);
        let (r1, rest) = rest.split_at(dim);
        let (r2, r3) = rest.split_at(dim);
        for ((((a, &x0), &x1), &x2), &x3) in acc.iter_mut().zip(r0).zip(r1).zip(r2).zip(r3) {
            *a += (widen(x0) + widen(x1)) + (widen(x2) + widen(x3));
        }
    }
    for r in quads.remainder().chunks_exact(dim) {
        for (a, &x) in acc.iter_mut().zip(r) {
            *a += widen(x);
        }
    }
}

#[inline(always)]
fn accumulate_body(bytes: &[u8], dtype: Dtype, acc: &mut [f32]) {
    match dtype {
        Dtype::F32 => match bytemuck::try_cast_slice::<u8, f32>(bytes) {
            Ok(src) => sum_rows(src, acc, |x| x),
            Err(_) => sum_rows(
                bytemuck::cast_slice::<u8, [u8; 4]>(bytes),
                acc,
                f32::from_le_bytes,
            ),
        },
        Dtype::F16 => match bytemuck::try_cast_slice::<u8, u16>(bytes) {
            Ok(src) => sum_rows(src, acc, f16_to_f32),
            Err(_) => sum_rows(bytemuck::cast_slice::<u8, [u8; 2]>(bytes), acc, |b| {
                f16_to_f32(u16::from_le_bytes(b))
            }),
        },
        Dtype::Bf16 => match bytemuck::try_cast_slice::<u8, u16>(bytes) {
            Ok(src) => sum_rows(src, acc, bf16_to_f32),
            Err(_) => sum_rows(bytemuck::cast_slice::<u8, [u8; 2]>(bytes), acc, |b| {
                bf16_to_f32(u16::from_le_bytes(b))
            }),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_rows_sum_to_the_same_bits_on_every_path() {
        // Odd sizes: a tail after the eight-wide chunks, and rows left after the quads.
        let (dim, rows) = (37, 11);
        let vals: Vec<u16> = (0..dim * rows)
            .map(|i| half::f16::from_f32(((i * 7919) % 2003) as f32 / 97.0 - 10.0).to_bits())
            .collect();
        let bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        let mut portable = vec![0.5f32; dim];
        accumulate_body(&bytes, Dtype::F16, &mut portable);
        let mut dispatched = vec![0.5f32; dim];
        accumulate_rows(&bytes, Dtype::F16, &mut dispatched).expect("sizes");
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&portable), bits(&dispatched));
        let want: Vec<f32> = (0..dim)
            .map(|j| {
                let col = (0..rows).map(|r| half::f16::from_bits(vals[r * dim + j]).to_f32());
                0.5 + col.map(f64::from).sum::<f64>() as f32
            })
            .collect();
        for (g, w) in dispatched.iter().zip(&want) {
            assert!((g - w).abs() < 1e-3, "{g} vs {w}");
        }
    }

    /// The other dtypes: the same body, compiled for the baseline target and for AVX2.
    #[test]
    fn bf16_and_f32_rows_sum_to_the_same_bits_on_every_path() {
        let (dim, rows) = (45, 9);
        let vals: Vec<f32> = (0..dim * rows)
            .map(|i| ((i * 7919) % 2003) as f32 / 97.0 - 10.0)
            .collect();
        let bf16: Vec<u8> = vals
            .iter()
            .flat_map(|&v| half::bf16::from_f32(v).to_bits().to_le_bytes())
            .collect();
        let f32s: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        for (dtype, bytes) in [(Dtype::Bf16, &bf16), (Dtype::F32, &f32s)] {
            let mut portable = vec![0.25f32; dim];
            accumulate_body(bytes, dtype, &mut portable);
            let mut dispatched = vec![0.25f32; dim];
            accumulate_rows(bytes, dtype, &mut dispatched).expect("sizes");
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&portable), bits(&dispatched), "{dtype:?}");
        }
    }

    #[test]
    fn f16_widening_is_exact_for_every_bit_pattern() {
        for bits in 0..=u16::MAX {
            let want = half::f16::from_bits(bits).to_f32();
            let got = f16_to_f32(bits);
            if want.is_nan() {
                assert!(got.is_nan(), "{bits:#06x}");
            } else {
                assert_eq!(got.to_bits(), want.to_bits(), "{bits:#06x}");
            }
        }
    }
}
