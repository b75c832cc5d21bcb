//! Rotary position embedding (RoPE) for heads laid out [rows, heads, head_dim].
//!
//! For pair i ∈ [0, d/2) at position p the angle is θ = p · base^(−2i/d), and a pair (a, b)
//! becomes (a cos θ − b sin θ, b cos θ + a sin θ). The half-split style (Llama/Gemma
//! `rotate_half`) pairs (x_i, x_{i+d/2}); the interleaved style (GPT-J) pairs (x_{2i}, x_{2i+1}).
//! Cos and sin are tabulated at start-up for positions up to a bound (computed in f64, stored in
//! f32), so rotating is multiply-adds only. Keys are rotated when `k_vis` arrives, off the
//! critical path; only the queries wait for the decode.

use ipc_schemas::RopeStyle;

/// Why a rotation could not run.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RopeError {
    #[error("head_dim {0} must be even and non-zero")]
    HeadDim(usize),
    #[error("RoPE base must be finite and > 1")]
    Base,
    #[error("position {pos} is outside the table's 0..{max}")]
    Position { pos: i32, max: usize },
    #[error("a table of {max_positions} positions × {head_dim} values overflows")]
    TableSize {
        max_positions: usize,
        head_dim: usize,
    },
    #[error("{got} values are not {rows} rows × {heads} heads × {head_dim}")]
    Shape {
        got: usize,
        rows: usize,
        heads: usize,
        head_dim: usize,
    },
}

/// Cos/sin tables for one (head_dim, base), for positions 0..max_positions.
#[derive(Clone, Debug)]
pub struct RopeTable {
    head_dim: usize,
    base: f32,
    max_positions: usize,
    cos: Vec<f32>,
    sin: Vec<f32>,
}

impl RopeTable {
    /// Builds the tables (start-up cost: max_positions × head_dim/2 sin/cos pairs).
    pub fn new(head_dim: usize, base: f32, max_positions: usize) -> Result<Self, RopeError> {
        if head_dim == 0 || !head_dim.is_multiple_of(2) {
            return Err(RopeError::HeadDim(head_dim));
        }
        if !(base.is_finite() && base > 1.0) {
            return Err(RopeError::Base);
        }
        let half = head_dim / 2;
        let n = max_positions
            .checked_mul(half)
            .ok_or(RopeError::TableSize {
                max_positions,
                head_dim,
            })?;
        let mut cos = vec![0f32; n];
        let mut sin = vec![0f32; n];
        for p in 0..max_positions {
            for i in 0..half {
                let inv = f64::from(base).powf(-2.0 * i as f64 / head_dim as f64);
                let (s, c) = (p as f64 * inv).sin_cos();
                cos[p * half + i] = c as f32;
                sin[p * half + i] = s as f32;
            }
        }
        Ok(RopeTable {
            head_dim,
            base,
            max_positions,
            cos,
            sin,
        })
    }

    /// Positions 0..max_positions are tabulated.
    pub fn max_positions(&self) -> usize {
        self.max_positions
    }

    pub fn head_dim(&self) -> usize {
        self.head_dim
    }

    pub fn base(&self) -> f32 {
        self.base
    }

    /// Rotates one head vector (head_dim values) at position `pos` in place.
    #[inline(always)]
    pub fn rotate_head(
        &self,
        head: &mut [f32],
        pos: i32,
        style: RopeStyle,
    ) -> Result<(), RopeError> {
        self.turn(head, pos, style, 1.0)
    }

    /// Undoes [`Self::rotate_head`]: rotates by −θ (e.g. to publish vectors that should *become*
    /// given ones once a receiver rotates them).
    pub fn unrotate_head(
        &self,
        head: &mut [f32],
        pos: i32,
        style: RopeStyle,
    ) -> Result<(), RopeError> {
        self.turn(head, pos, style, -1.0)
    }

    #[inline(always)]
    fn turn(
        &self,
        head: &mut [f32],
        pos: i32,
        style: RopeStyle,
        sign: f32,
    ) -> Result<(), RopeError> {
        let (d, half) = (self.head_dim, self.head_dim / 2);
        if head.len() != d {
            return Err(RopeError::Shape {
                got: head.len(),
                rows: 1,
                heads: 1,
                head_dim: d,
            });
        }
        let p = usize::try_from(pos)
            .ok()
            .filter(|&p| p < self.max_positions)
            .ok_or(RopeError::Position {
                pos,
                max: self.max_positions,
            })?;
        let (cos, sin) = (
            &self.cos[p * half..(p + 1) * half],
            &self.sin[p * half..(p + 1) * half],
        );
        // Zipped rather than indexed: an indexed loop kept a bounds check that left its last
        // eight pairs to scalar code (an eighth of each key's rotation at head_dim 128).
        match style {
            RopeStyle::HalfSplit => {
                let (a, b) = head.split_at_mut(half);
                for (((a, b), &c), &s) in a.iter_mut().zip(b.iter_mut()).zip(cos).zip(sin) {
                    let (x0, x1, s) = (*a, *b, sign * s);
                    *a = x0 * c - x1 * s;
                    *b = x1 * c + x0 * s;
                }
            }
            RopeStyle::Interleaved => {
                for ((pair, &c), &s) in head.chunks_exact_mut(2).zip(cos).zip(sin) {
                    let (x0, x1, s) = (pair[0], pair[1], sign * s);
                    pair[0] = x0 * c - x1 * s;
                    pair[1] = x1 * c + x0 * s;
                }
            }
        }
        Ok(())
    }

    /// Rotates `x` ([rows, heads, head_dim], row r at `positions[r]`) in place. Compiled for
    /// the baseline target and with AVX2, chosen at run time; both give the same bits (the same
    /// multiplies and adds, none fused).
    pub fn rotate(
        &self,
        x: &mut [f32],
        heads: usize,
        positions: &[i32],
        style: RopeStyle,
    ) -> Result<(), RopeError> {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above), the only requirement of
                // calling a function compiled with that target feature.
                return unsafe { self.rotate_avx2(x, heads, positions, style) };
            }
        }
        self.rotate_body(x, heads, positions, style)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn rotate_avx2(
        &self,
        x: &mut [f32],
        heads: usize,
        positions: &[i32],
        style: RopeStyle,
    ) -> Result<(), RopeError> {
        self.rotate_body(x, heads, positions, style)
    }

    #[inline(always)]
    fn rotate_body(
        &self,
        x: &mut [f32],
        heads: usize,
        positions: &[i32],
        style: RopeStyle,
    ) -> Result<(), RopeError> {
        let d = self.head_dim;
        let rows = positions.len();
        let shape = RopeError::Shape {
            got: x.len(),
            rows,
            heads,
            head_dim: d,
        };
        let row_len = heads.checked_mul(d).ok_or(shape.clone())?;
        if rows.checked_mul(row_len) != Some(x.len()) {
            return Err(shape);
        }
        if row_len == 0 {
            // No heads: nothing to rotate (and no zero-sized chunks to split rows into).
            return Ok(());
        }
        for (row, &pos) in x.chunks_exact_mut(row_len).zip(positions) {
            for head in row.chunks_exact_mut(d) {
                self.rotate_head(head, pos, style)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A CPU without AVX2 runs the baseline body: it gives the bits the dispatched one gives
    /// here, so a verdict does not depend on the machine's SIMD level.
    #[test]
    fn rotations_are_the_same_bits_on_every_path() {
        let (d, heads, rows) = (136, 3, 9);
        let table = RopeTable::new(d, 10_000.0, 64).expect("table");
        let x: Vec<f32> = (0..rows * heads * d)
            .map(|i| ((i * 7919) % 2003) as f32 / 501.0 - 2.0)
            .collect();
        let positions: Vec<i32> = (0..rows as i32).map(|r| 3 * r + 2).collect();
        for style in [RopeStyle::HalfSplit, RopeStyle::Interleaved] {
            let (mut a, mut b) = (x.clone(), x.clone());
            table
                .rotate(&mut a, heads, &positions, style)
                .expect("rotate");
            table
                .rotate_body(&mut b, heads, &positions, style)
                .expect("rotate");
            assert_ne!(a, x, "{style:?} rotated nothing");
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a), bits(&b), "{style:?}");
        }
    }
}
