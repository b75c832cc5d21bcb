//! Token mean-pooling: h̄ = (1/|R|) Σ_{i∈R} h_i over a token range R = [start, end) of an
//! N × D hidden-state tensor in f32, f16 or bf16, accumulated in f32.

use core::ops::Range;

use ipc_schemas::Dtype;

use super::convert::{accumulate_rows, ConvertError};

/// Why pooling could not run.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PoolError {
    #[error("token range {start}..{end} is empty or outside 0..{n_tokens}")]
    Range {
        start: usize,
        end: usize,
        n_tokens: usize,
    },
    #[error("tensor is {got} bytes; {n_tokens} × {dim} {dtype} needs {expected}")]
    Size {
        got: usize,
        expected: usize,
        n_tokens: usize,
        dim: usize,
        dtype: Dtype,
    },
    #[error("{n_tokens} × {dim} {dtype} values overflow")]
    Overflow {
        n_tokens: usize,
        dim: usize,
        dtype: Dtype,
    },
    #[error("output holds {got} values, dim is {dim}")]
    Output { got: usize, dim: usize },
    #[error(transparent)]
    Convert(#[from] ConvertError),
}

/// Mean of rows `range` of the `n_tokens` × `dim` tensor `data` (raw bytes of `dtype`) into `out`.
pub fn mean_pool(
    data: &[u8],
    dtype: Dtype,
    n_tokens: usize,
    dim: usize,
    range: Range<usize>,
    out: &mut [f32],
) -> Result<(), PoolError> {
    let expected = n_tokens
        .checked_mul(dim)
        .and_then(|n| n.checked_mul(dtype.size()))
        .ok_or(PoolError::Overflow {
            n_tokens,
            dim,
            dtype,
        })?;
    if data.len() != expected {
        return Err(PoolError::Size {
            got: data.len(),
            expected,
            n_tokens,
            dim,
            dtype,
        });
    }
    if out.len() != dim {
        return Err(PoolError::Output {
            got: out.len(),
            dim,
        });
    }
    if range.start >= range.end || range.end > n_tokens {
        return Err(PoolError::Range {
            start: range.start,
            end: range.end,
            n_tokens,
        });
    }
    out.fill(0.0);
    let row_bytes = dim * dtype.size();
    accumulate_rows(
        &data[range.start * row_bytes..range.end * row_bytes],
        dtype,
        out,
    )?;
    let inv = 1.0 / (range.end - range.start) as f32;
    out.iter_mut().for_each(|v| *v *= inv);
    Ok(())
}
