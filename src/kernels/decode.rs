//! Action decoding and the probe distance (docs/MONITORS.md §1), shared by sidecar and router.
//!
//! Decoding (OpenVLA/LIBERO): a_i = 0.5 (x_i + 1)(high_i − low_i) + low_i where the
//! un-normalisation mask is 1, else a_i = x_i; then the three translation dims are scaled by
//! `translation_scale_m` (metres) and the three rotation dims after `rotation_index` by
//! `rotation_scale_rad`; the gripper dim stays un-normalised. The gripper closes a row when
//! `gripper_sign · (a_g − gripper_threshold) > 0`.
//!
//! Motion of the executed rows (the first H_exec): per-row translations, rotated into the base
//! frame by the current end-effector orientation when deltas are in the EE frame, summed into
//! the net translation v; the closing point p_close = tool + the translations of the rows up to
//! and including the first closing row.
//!
//! Distance d_t: if the executed rows close the gripper (grasp phase), d = ‖p̂ − p_close‖;
//! otherwise (approach) with w = p̂ − tool: d = ‖w‖ when v ≈ 0, +∞ when w·v < 0 (moving away),
//! else the distance from p̂ to the ray tool + s v, ‖w − (w·v / ‖v‖²) v‖.

use ipc_schemas::{ActionDecoding, DeltaFrame, Phase};

use super::geometry::{add, dot, norm, quat_rotate, scale, sub};

/// Why decoding could not run.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("chunk of {got} values is not {rows} rows of action dim {dim}")]
    Shape { got: usize, rows: usize, dim: usize },
    #[error("output holds {got} values, the chunk has {want}")]
    Output { got: usize, want: usize },
    #[error("executed horizon {exec} exceeds the chunk's {rows} rows")]
    Horizon { exec: usize, rows: usize },
    #[error("the decoding block is invalid: {0}")]
    Block(&'static str),
}

fn check_block(dec: &ActionDecoding) -> Result<usize, DecodeError> {
    let d = dec.action_dim as usize;
    if d == 0 || d > dec.low.len() {
        return Err(DecodeError::Block("action_dim"));
    }
    if dec.translation_index as usize + 3 > d || dec.rotation_index as usize + 3 > d {
        return Err(DecodeError::Block("translation or rotation index"));
    }
    if dec.gripper_index >= d as i32 {
        return Err(DecodeError::Block("gripper_index"));
    }
    Ok(d)
}

/// Decodes `rows` rows of raw model outputs into metric units (`out` has the same shape).
pub fn decode_chunk(
    raw: &[f32],
    rows: usize,
    dec: &ActionDecoding,
    out: &mut [f32],
) -> Result<(), DecodeError> {
    let d = check_block(dec)?;
    if rows.checked_mul(d) != Some(raw.len()) {
        return Err(DecodeError::Shape {
            got: raw.len(),
            rows,
            dim: d,
        });
    }
    if out.len() != raw.len() {
        return Err(DecodeError::Output {
            got: out.len(),
            want: raw.len(),
        });
    }
    let (t0, r0) = (dec.translation_index as usize, dec.rotation_index as usize);
    for (x, o) in raw.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        for i in 0..d {
            let a = if dec.unnormalize_mask[i] == 1 {
                0.5 * (x[i] + 1.0) * (dec.high[i] - dec.low[i]) + dec.low[i]
            } else {
                x[i]
            };
            o[i] = if (t0..t0 + 3).contains(&i) {
                a * dec.translation_scale_m
            } else if (r0..r0 + 3).contains(&i) {
                a * dec.rotation_scale_rad
            } else {
                a
            };
        }
    }
    Ok(())
}

/// Whether a decoded row closes the gripper (false when the block has no gripper).
pub fn gripper_closes(row: &[f32], dec: &ActionDecoding) -> bool {
    usize::try_from(dec.gripper_index)
        .ok()
        .and_then(|g| row.get(g))
        .is_some_and(|&a| dec.gripper_sign * (a - dec.gripper_threshold) > 0.0)
}

/// What the executed rows of a decoded chunk do, in the base frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Motion {
    /// Sum of the executed rows' translations, metres.
    pub net_translation: [f32; 3],
    /// First executed row that closes the gripper.
    pub close_row: Option<usize>,
    /// Translation from the current tool position to where the gripper closes.
    pub to_close: [f32; 3],
}

/// The motion of the first `exec` rows of a decoded chunk for a tool at orientation `ee_quat`.
pub fn chunk_motion(
    decoded: &[f32],
    exec: usize,
    dec: &ActionDecoding,
    ee_quat: [f32; 4],
) -> Result<Motion, DecodeError> {
    let d = check_block(dec)?;
    let rows = decoded.len() / d;
    if decoded.len() != rows * d {
        return Err(DecodeError::Shape {
            got: decoded.len(),
            rows,
            dim: d,
        });
    }
    if exec > rows {
        return Err(DecodeError::Horizon { exec, rows });
    }
    let ee_frame = DeltaFrame::try_from(dec.delta_frame) == Ok(DeltaFrame::Ee);
    let t0 = dec.translation_index as usize;
    let mut m = Motion {
        net_translation: [0.0; 3],
        close_row: None,
        to_close: [0.0; 3],
    };
    for (r, row) in decoded.chunks_exact(d).take(exec).enumerate() {
        let t = [row[t0], row[t0 + 1], row[t0 + 2]];
        let t = if ee_frame { quat_rotate(ee_quat, t) } else { t };
        m.net_translation = add(m.net_translation, t);
        if m.close_row.is_none() && gripper_closes(row, dec) {
            m.close_row = Some(r);
            m.to_close = m.net_translation;
        }
    }
    Ok(m)
}

/// The probe distance d_t and the phase it was measured in.
pub fn probe_distance(p_hat: [f32; 3], tool: [f32; 3], motion: &Motion) -> (Phase, f32) {
    if motion.close_row.is_some() {
        return (Phase::Grasp, norm(sub(p_hat, add(tool, motion.to_close))));
    }
    let w = sub(p_hat, tool);
    let v = motion.net_translation;
    let vv = dot(v, v);
    let d = if vv < 1e-18 {
        norm(w)
    } else if dot(w, v) < 0.0 {
        f32::INFINITY
    } else {
        norm(sub(w, scale(v, dot(w, v) / vv)))
    };
    (Phase::Approach, d)
}
