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

/// Adds the elements of `bytes` (`acc.len()` elements of `dtype`) to `acc`. Compiled for the
/// baseline target and with AVX2, chosen at run time.
pub fn accumulate(bytes: &[u8], dtype: Dtype, acc: &mut [f32]) -> Result<(), ConvertError> {
    if bytes.len() != acc.len() * dtype.size() {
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
fn accumulate_body(bytes: &[u8], dtype: Dtype, acc: &mut [f32]) {
    match dtype {
        Dtype::F32 => match bytemuck::try_cast_slice::<u8, f32>(bytes) {
            Ok(src) => acc.iter_mut().zip(src).for_each(|(a, s)| *a += s),
            Err(_) => acc
                .iter_mut()
                .zip(bytes.chunks_exact(4))
                .for_each(|(a, b)| *a += f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        },
        Dtype::F16 | Dtype::Bf16 => {
            let widen = if dtype == Dtype::F16 {
                f16_to_f32
            } else {
                bf16_to_f32
            };
            match bytemuck::try_cast_slice::<u8, u16>(bytes) {
                Ok(src) if dtype == Dtype::F16 => acc
                    .iter_mut()
                    .zip(src)
                    .for_each(|(a, &h)| *a += f16_to_f32(h)),
                Ok(src) => acc
                    .iter_mut()
                    .zip(src)
                    .for_each(|(a, &h)| *a += bf16_to_f32(h)),
                Err(_) => acc
                    .iter_mut()
                    .zip(bytes.chunks_exact(2))
                    .for_each(|(a, b)| *a += widen(u16::from_le_bytes([b[0], b[1]]))),
            }
        }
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
