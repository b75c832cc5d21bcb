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
