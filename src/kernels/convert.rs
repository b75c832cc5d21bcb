//! Element conversion of raw little-endian tensor bytes (f32, f16, bf16) to f32.
//!
//! Payloads are 64-byte aligned, so f32 rows are read in place; f16 goes through `half`'s
//! converter (F16C where the CPU has it, detected at run time); bf16 is the upper half of an f32
//! and widens with a shift.

use half::f16;
use ipc_schemas::Dtype;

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
        Dtype::F16 => match bytemuck::try_cast_slice::<u8, f16>(bytes) {
            Ok(src) => {
                use half::slice::HalfFloatSliceExt;
                src.convert_to_f32_slice(out);
            }
            Err(_) => {
                for (o, b) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                    *o = f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32();
                }
            }
        },
        Dtype::Bf16 => {
            for (o, b) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                *o = f32::from_bits(u32::from(u16::from_le_bytes([b[0], b[1]])) << 16);
            }
        }
    }
    Ok(())
}

/// Adds the elements of `bytes` (`acc.len()` elements of `dtype`) to `acc`, converting through
/// `tmp` in blocks so f16 rows use the fast converter without a row-sized buffer.
pub fn accumulate(
    bytes: &[u8],
    dtype: Dtype,
    acc: &mut [f32],
    tmp: &mut [f32],
) -> Result<(), ConvertError> {
    let size = dtype.size();
    if bytes.len() != acc.len() * size || tmp.is_empty() {
        return Err(ConvertError::Size {
            dtype,
            got: bytes.len(),
            want: acc.len(),
        });
    }
    match dtype {
        Dtype::F32 => match bytemuck::try_cast_slice::<u8, f32>(bytes) {
            Ok(src) => acc.iter_mut().zip(src).for_each(|(a, s)| *a += s),
            Err(_) => acc
                .iter_mut()
                .zip(bytes.chunks_exact(4))
                .for_each(|(a, b)| *a += f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        },
        Dtype::Bf16 => acc
            .iter_mut()
            .zip(bytes.chunks_exact(2))
            .for_each(|(a, b)| {
                *a += f32::from_bits(u32::from(u16::from_le_bytes([b[0], b[1]])) << 16)
            }),
        Dtype::F16 => {
            for (a, b) in acc
                .chunks_mut(tmp.len())
                .zip(bytes.chunks(tmp.len() * size))
            {
                let t = &mut tmp[..a.len()];
                to_f32(b, dtype, t)?;
                a.iter_mut().zip(t.iter()).for_each(|(x, y)| *x += y);
            }
        }
    }
    Ok(())
}
