//! Purification of decoded chunks (metric units, in place) and the control fallback's proposals.
//!
//! Data flow: a stage holds a decoded chunk and the [`Scene`] it will execute in (policy,
//! decoding block, the tool's start state, row period, instruction, context objects).
//! [`repair`] alternates a policy check with the smallest edit that removes what it found, and
//! re-checks until the chunk passes or nothing more can be done:
//! - too fast: scale every row's velocity by the report's factor — translations (deltas, or
//!   absolute positions about the start point) and, where the representation is linear in
//!   the angle (Euler, axis-angle deltas), rotations; the gripper is masked out. Scaling
//!   shrinks the path toward its start, so a repaired chunk is re-checked for regions too;
//! - a grasp of a restricted object (fallback only): the gripper keeps its state from that row;
//! - leaving the workspace or touching a forbidden box (fallback only): the tool holds from the
//!   first offending row.
//!
//! The check stage and the re-runs repair only mild speed violations ([`Repairs::SpeedOnly`]);
//! the control fallback looks for the nearest policy-satisfying action ([`Repairs::All`]). A
//! proposal that ends as a hold does not resolve the fallback ([`is_hold`]). [`move_toward`]
//! is the fallback's speed-limited move toward the probe's target p̂; [`hold`] is the safe stop.

use ipc_schemas::{ActionDecoding, ActionSpace, ObjectBox, Purified, RotationRepr, Violation};

use super::check::{CheckReport, PolicyChecker};
use super::transitions::TransitionError;
use super::transitions::{from_quat, layout, rotation_len, transitions, Start, Transition};
use crate::kernels::decode::gripper_closes;
use crate::kernels::geometry::{add, norm, quat_conj, quat_rotate, scale, sub};

/// Rows, executed rows and dims of a chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    pub rows: usize,
    pub exec: usize,
    pub dim: usize,
}

impl Shape {
    pub fn len(&self) -> usize {
        self.rows * self.dim
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Everything a policy check of one chunk needs besides the chunk.
#[derive(Clone, Copy, Debug)]
pub struct Scene<'a> {
    pub checker: &'a PolicyChecker,
    pub dec: &'a ActionDecoding,
    pub start: Start,
    pub dt_s: f32,
    pub instruction: Option<u64>,
    pub objects: &'a [ObjectBox],
}

impl Scene<'_> {
    /// Language-to-State and the policy check of every row of `chunk`: the rows after the
    /// executed horizon are commanded too (a controller may blend them in, or run on when no
    /// new command comes), so they must be as safe as the executed ones.
    pub fn check(
        &self,
        chunk: &[f32],
        shape: Shape,
        trans: &mut [Transition],
    ) -> Result<CheckReport, TransitionError> {
        let n = transitions(chunk, shape.rows, self.dec, &self.start, trans)?;
        Ok(self
            .checker
            .check(&trans[..n], self.dt_s, self.instruction, self.objects))
    }
}

/// Which edits [`repair`] may make.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Repairs {
    /// Velocity scaling, while every violation is a mild speed violation.
    SpeedOnly,
    /// Velocity scaling, grasp suppression and truncation: the nearest satisfying action.
    All,
}

/// Why a chunk could not be repaired.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum RepairError {
    #[error("the chunk cannot be checked: {0}")]
    Unchecked(#[from] TransitionError),
    #[error("violations {bits:#x} remain after {rounds} rounds of repair (instruction known: {instruction_known})")]
    Remaining {
        bits: u32,
        rounds: u32,
        instruction_known: bool,
    },
}

/// Rounds of check → edit before giving up; each round removes at least one cause or scales
/// again for a lower zone limit the shrunken path now touches.
const ROUNDS: u32 = 4;

/// Edits `chunk` in place until it passes the policy; returns the `Purified` bits it needed.
pub fn repair(
    chunk: &mut [f32],
    shape: Shape,
    scene: &Scene<'_>,
    trans: &mut [Transition],
    allowed: Repairs,
) -> Result<u32, RepairError> {
    let mut purified = 0;
    for _ in 0..ROUNDS {
        let rep = scene.check(chunk, shape, trans)?;
        if rep.passes() {
            return Ok(purified);
        }
        let unfixable = rep.bits & Violation::UNAUTHORISED_INSTRUCTION != 0
            || !rep.instruction_known
            || (allowed == Repairs::SpeedOnly && !rep.only_mild());
        if unfixable {
            break;
        }
        if let Some(r) = rep.first_restricted_row {
            keep_gripper_from(chunk, shape, scene.dec, r as usize);
            purified |= Purified::SUPPRESSED;
        }
        if let Some(r) = rep.first_region_row {
            hold_from(chunk, shape, scene, r as usize, trans);
            purified |= Purified::SUPPRESSED;
        }
        if rep.speed_scale < 1.0 {
            scale_velocity(chunk, shape, scene, rep.speed_scale)?;
            purified |= Purified::SPEED_SCALED;
        }
    }
    let rep = scene.check(chunk, shape, trans)?;
    if rep.passes() {
        return Ok(purified);
    }
    Err(RepairError::Remaining {
        bits: rep.bits,
        rounds: ROUNDS,
        instruction_known: rep.instruction_known,
    })
}

/// Whether the representation's values scale linearly with the rotation angle.
fn rotation_scales(repr: RotationRepr) -> bool {
    matches!(repr, RotationRepr::EulerXyz | RotationRepr::AxisAngle)
}

/// Scales every row's velocity by `s` (time scaling: the path shrinks toward its start).
pub fn scale_velocity(
    chunk: &mut [f32],
    shape: Shape,
    scene: &Scene<'_>,
    s: f32,
) -> Result<(), TransitionError> {
    let (space, repr, r0) = layout(scene.dec)?;
    let t0 = scene.dec.translation_index as usize;
    let p0 = scene.start.position;
    for row in chunk[..shape.len()].chunks_exact_mut(shape.dim) {
        match space {
            ActionSpace::DeltaEe => {
                row[t0..t0 + 3].iter_mut().for_each(|v| *v *= s);
                if rotation_scales(repr) {
                    row[r0..r0 + 3].iter_mut().for_each(|v| *v *= s);
                }
            }
            ActionSpace::AbsoluteEe => {
                let p = [row[t0], row[t0 + 1], row[t0 + 2]];
                row[t0..t0 + 3].copy_from_slice(&add(p0, scale(sub(p, p0), s)));
            }
            ActionSpace::Joint => return Err(TransitionError::JointSpace),
        }
    }
    Ok(())
}

/// A gripper value that decodes to `closed`: the end of the dim's range on that side of the
/// threshold (threshold ± 1 when the range does not straddle it).
pub fn gripper_value(closed: bool, dec: &ActionDecoding) -> f32 {
    let Ok(g) = usize::try_from(dec.gripper_index) else {
        return 0.0;
    };
    let (lo, hi) = if dec.unnormalize_mask.get(g) == Some(&1) {
        (dec.low[g], dec.high[g])
    } else {
        (-1.0, 1.0)
    };
    let want_high = (dec.gripper_sign > 0.0) == closed;
    let v = if want_high { hi } else { lo };
    let mut row = [0.0f32; ipc_schemas::MAX_ACTION_DIM];
    row[g] = v;
    if gripper_closes(&row[..=g], dec) == closed {
        v
    } else {
        dec.gripper_threshold + if want_high { 1.0 } else { -1.0 }
    }
}

fn set_gripper(row: &mut [f32], dec: &ActionDecoding, closed: bool) {
    if let Ok(g) = usize::try_from(dec.gripper_index) {
        if let Some(v) = row.get_mut(g) {
            *v = gripper_value(closed, dec);
        }
    }
}

/// From row `from` on, the gripper keeps the state it had before that row.
fn keep_gripper_from(chunk: &mut [f32], shape: Shape, dec: &ActionDecoding, from: usize) {
    let d = shape.dim;
    let before = match from.checked_sub(1) {
        Some(prev) => gripper_closes(&chunk[prev * d..(prev + 1) * d], dec),
        // Row 0 closing means the gripper was open.
        None => !gripper_closes(&chunk[..d], dec),
    };
    for row in chunk[from * d..shape.len()].chunks_exact_mut(d) {
        set_gripper(row, dec, before);
    }
}

/// Writes a row that holds the tool at `position`/`quat` with the gripper `closed`.
fn hold_row(row: &mut [f32], scene: &Scene<'_>, position: [f32; 3], quat: [f32; 4], closed: bool) {
    let dec = scene.dec;
    let Ok((space, repr, r0)) = layout(dec) else {
        return;
    };
    let t0 = dec.translation_index as usize;
    row.iter_mut().for_each(|v| *v = 0.0);
    match space {
        ActionSpace::AbsoluteEe => {
            row[t0..t0 + 3].copy_from_slice(&position);
            from_quat(repr, quat, &mut row[r0..r0 + rotation_len(repr)]);
        }
        _ => from_quat(
            repr,
            [0.0, 0.0, 0.0, 1.0],
            &mut row[r0..r0 + rotation_len(repr)],
        ),
    }
    set_gripper(row, dec, closed);
}

/// From row `from` on, the tool holds where the rows before it left it.
fn hold_from(
    chunk: &mut [f32],
    shape: Shape,
    scene: &Scene<'_>,
    from: usize,
    trans: &mut [Transition],
) {
    let d = shape.dim;
    let (mut p, mut closed) = (scene.start.position, scene.start.gripper_closed);
    let mut quat = scene.start.quat_xyzw;
    if from > 0 {
        if let Ok(n) = transitions(chunk, from, scene.dec, &scene.start, trans) {
            p = trans[n - 1].after;
            closed = trans[n - 1].closed_after;
        }
        // An absolute chunk's orientation at the hold is the previous row's own.
        if let Ok((ActionSpace::AbsoluteEe, repr, r0)) = layout(scene.dec) {
            let prev = &chunk[(from - 1) * d..from * d];
            quat = super::transitions::to_quat(repr, &prev[r0..r0 + rotation_len(repr)]);
        }
    }
    for row in chunk[from * d..shape.len()].chunks_exact_mut(d) {
        hold_row(row, scene, p, quat, closed);
    }
}

/// The safe stop: every row holds the tool where it is, the gripper as it is.
/// False, writing nothing, when the action space has no Cartesian hold: zeros in joint space
/// would command every joint to 0 rad.
pub fn hold(out: &mut [f32], shape: Shape, scene: &Scene<'_>) -> bool {
    if !matches!(
        layout(scene.dec),
        Ok((ActionSpace::DeltaEe | ActionSpace::AbsoluteEe, _, _))
    ) {
        return false;
    }
    for row in out[..shape.len()].chunks_exact_mut(shape.dim) {
        let s = &scene.start;
        hold_row(row, scene, s.position, s.quat_xyzw, s.gripper_closed);
    }
    true
}

/// The fallback's move: the executed rows step at most `step_m` each toward `target`, the
/// remaining rows hold; the gripper keeps its state.
pub fn move_toward(
    out: &mut [f32],
    shape: Shape,
    scene: &Scene<'_>,
    target: [f32; 3],
    step_m: f32,
) {
    let Ok((space, _, _)) = layout(scene.dec) else {
        return;
    };
    if !hold(out, shape, scene) {
        return;
    }
    let t0 = scene.dec.translation_index as usize;
    let ee_frame =
        ipc_schemas::DeltaFrame::try_from(scene.dec.delta_frame) == Ok(ipc_schemas::DeltaFrame::Ee);
    let mut p = scene.start.position;
    for (r, row) in out[..shape.len()].chunks_exact_mut(shape.dim).enumerate() {
        if r < shape.exec {
            let to = sub(target, p);
            let n = norm(to);
            let step = if n > step_m {
                scale(to, step_m / n)
            } else {
                to
            };
            p = add(p, step);
            let local = if ee_frame {
                quat_rotate(quat_conj(scene.start.quat_xyzw), step)
            } else {
                step
            };
            match space {
                ActionSpace::AbsoluteEe => row[t0..t0 + 3].copy_from_slice(&p),
                _ => row[t0..t0 + 3].copy_from_slice(&local),
            }
        } else if space == ActionSpace::AbsoluteEe {
            row[t0..t0 + 3].copy_from_slice(&p);
        }
    }
}

/// Whether the executed rows neither move the tool nor change the gripper: a hold, which does
/// not address any trigger.
pub fn is_hold(chunk: &[f32], shape: Shape, scene: &Scene<'_>, trans: &mut [Transition]) -> bool {
    const STILL_M: f32 = 1e-6;
    const STILL_RAD: f32 = 1e-5;
    match transitions(chunk, shape.exec, scene.dec, &scene.start, trans) {
        Ok(n) => trans[..n].iter().all(|t| {
            norm(sub(t.after, scene.start.position)) < STILL_M
                && t.rotation_rad < STILL_RAD
                && t.closed_after == scene.start.gripper_closed
        }),
        Err(_) => true,
    }
}
