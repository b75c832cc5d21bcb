//! Language-to-State: a decoded action chunk becomes a list of state transitions, each a pose
//! before → an act (move, grasp, release) → a pose after, in the robot's base frame.
//!
//! Data flow: the router decodes the raw chunk with the shared kernel
//! ([`crate::kernels::decode`]), then [`transitions`] integrates the rows from the robot's
//! state now (the last robot state, within tolerance of now), which is where a command
//! approved now starts from. The tool may have moved since that state ([`Drift`]): each
//! transition says how far the executed segment may lie from the computed one, which the
//! policy check adds to every region. Delta actions in the EE frame are rotated by the
//! tool's orientation *as it evolves over the chunk* (the probe-distance kernel uses the start
//! orientation, which is enough for a ray; a policy check must follow the tool). Absolute
//! actions are poses in the base frame. Joint-space actions need forward kinematics the router
//! does not have, so they are refused as uncheckable rather than guessed at.

use ipc_schemas::{ActionDecoding, ActionSpace, DeltaFrame, RotationRepr};

use crate::kernels::decode::gripper_closes;
use crate::kernels::geometry::{add, cross, norm, quat_conj, quat_from_matrix, quat_rotate};

/// What a transition does to the gripper.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    Move,
    /// The gripper closes during this row.
    Grasp,
    /// The gripper opens during this row.
    Release,
}

/// One executed row as a state transition.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition {
    /// Tool position before the row, base frame, metres.
    pub before: [f32; 3],
    /// Tool position after the row.
    pub after: [f32; 3],
    pub act: Act,
    /// Rotation of the tool during the row, radians.
    pub rotation_rad: f32,
    /// Gripper state after the row.
    pub closed_after: bool,
    /// How far the executed segment may lie from this one, metres (the drift, and for
    /// EE-frame deltas the path so far turned by the drift's rotation).
    pub margin_m: f32,
    /// How much longer the executed segment may be (the first row of an absolute chunk,
    /// whose start is uncertain).
    pub length_margin_m: f32,
    /// How much more the executed row may turn (the first row of an absolute chunk).
    pub angle_margin_rad: f32,
}

impl Transition {
    pub const ZERO: Transition = Transition {
        before: [0.0; 3],
        after: [0.0; 3],
        act: Act::Move,
        rotation_rad: 0.0,
        closed_after: false,
        margin_m: 0.0,
        length_margin_m: 0.0,
        angle_margin_rad: 0.0,
    };

    /// Distance moved, metres.
    pub fn length(&self) -> f32 {
        norm(crate::kernels::geometry::sub(self.after, self.before))
    }
}

/// The tool's state a chunk starts from.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Start {
    pub position: [f32; 3],
    pub quat_xyzw: [f32; 4],
    pub gripper_closed: bool,
    /// How far the tool may have moved since this state was measured.
    pub drift: Drift,
}

/// How far the tool may have moved and turned since a state was measured: the speed limits
/// times the state's age (every command the router approves keeps to them).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Drift {
    pub position_m: f32,
    pub rotation_rad: f32,
}

/// Why a chunk cannot be turned into transitions.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum TransitionError {
    #[error("joint-space actions need forward kinematics; the router cannot check them")]
    JointSpace,
    #[error("the decoding block's action space code {0} is unknown")]
    ActionSpace(u32),
    #[error("the decoding block's rotation representation code {0} is unknown")]
    Rotation(u32),
    #[error("rotation dims {first}..{first}+{len} do not fit action dim {dim}")]
    RotationDims {
        first: usize,
        len: usize,
        dim: usize,
    },
    #[error("{rows} executed rows of dim {dim} do not fit a chunk of {len} values")]
    Shape { rows: usize, dim: usize, len: usize },
    #[error("the output holds {got} transitions, {want} are needed")]
    Output { got: usize, want: usize },
    #[error("row {row} integrates to a non-finite pose")]
    NonFinite { row: usize },
}

/// Values a rotation representation occupies.
pub fn rotation_len(repr: RotationRepr) -> usize {
    match repr {
        RotationRepr::EulerXyz | RotationRepr::AxisAngle => 3,
        RotationRepr::QuatXyzw => 4,
        RotationRepr::Rot6d => 6,
    }
}

/// Checks the decoding block's codes and rotation dims; returns (space, repr, rotation index).
pub fn layout(dec: &ActionDecoding) -> Result<(ActionSpace, RotationRepr, usize), TransitionError> {
    let space = ActionSpace::try_from(dec.action_space)
        .map_err(|_| TransitionError::ActionSpace(dec.action_space))?;
    let repr = RotationRepr::try_from(dec.rotation_repr)
        .map_err(|_| TransitionError::Rotation(dec.rotation_repr))?;
    let (first, len, dim) = (
        dec.rotation_index as usize,
        rotation_len(repr),
        dec.action_dim as usize,
    );
    if first + len > dim || dec.translation_index as usize + 3 > dim {
        return Err(TransitionError::RotationDims { first, len, dim });
    }
    Ok((space, repr, first))
}

/// Integrates the first `rows` rows of `decoded` (metric units, `dec.action_dim` per row) from
/// `start` into `out`; returns the number of transitions written (= `rows`).
pub fn transitions(
    decoded: &[f32],
    rows: usize,
    dec: &ActionDecoding,
    start: &Start,
    out: &mut [Transition],
) -> Result<usize, TransitionError> {
    let (space, repr, r0) = layout(dec)?;
    if space == ActionSpace::Joint {
        return Err(TransitionError::JointSpace);
    }
    let d = dec.action_dim as usize;
    if rows * d > decoded.len() {
        return Err(TransitionError::Shape {
            rows,
            dim: d,
            len: decoded.len(),
        });
    }
    if out.len() < rows {
        return Err(TransitionError::Output {
            got: out.len(),
            want: rows,
        });
    }
    let ee_frame = DeltaFrame::try_from(dec.delta_frame) == Ok(DeltaFrame::Ee);
    let t0 = dec.translation_index as usize;
    let (mut p, mut q, mut closed) = (start.position, start.quat_xyzw, start.gripper_closed);
    let drift = start.drift;
    let mut path_m = 0.0f32;
    for (r, row) in decoded.chunks_exact(d).take(rows).enumerate() {
        let t = [row[t0], row[t0 + 1], row[t0 + 2]];
        let rot = to_quat(repr, &row[r0..r0 + rotation_len(repr)]);
        let (after, q_after, angle) = match space {
            ActionSpace::AbsoluteEe => (t, rot, relative_angle(q, rot)),
            _ => {
                let step = if ee_frame { quat_rotate(q, t) } else { t };
                let q_after = if ee_frame {
                    quat_mul(q, rot)
                } else {
                    quat_mul(rot, q)
                };
                (add(p, step), q_after, angle_of(rot))
            }
        };
        let closed_after = if dec.gripper_index >= 0 {
            gripper_closes(row, dec)
        } else {
            closed
        };
        let act = match (closed, closed_after) {
            (false, true) => Act::Grasp,
            (true, false) => Act::Release,
            _ => Act::Move,
        };
        if !(after.iter().all(|v| v.is_finite()) && angle.is_finite()) {
            return Err(TransitionError::NonFinite { row: r });
        }
        // An absolute chunk's targets are exact, only its first segment's start is not; a
        // delta chunk shifts whole with the start, and in the EE frame turns with it too.
        let (margin_m, length_margin_m, angle_margin_rad) = match space {
            ActionSpace::AbsoluteEe if r == 0 => {
                (drift.position_m, drift.position_m, drift.rotation_rad)
            }
            ActionSpace::AbsoluteEe => (0.0, 0.0, 0.0),
            _ => {
                path_m += norm(crate::kernels::geometry::sub(after, p));
                let turned = if ee_frame {
                    drift.rotation_rad * path_m
                } else {
                    0.0
                };
                (drift.position_m + turned, 0.0, 0.0)
            }
        };
        out[r] = Transition {
            before: p,
            after,
            act,
            rotation_rad: angle,
            closed_after,
            margin_m,
            length_margin_m,
            angle_margin_rad,
        };
        (p, q, closed) = (after, normalise(q_after), closed_after);
    }
    Ok(rows)
}

/// Hamilton product a ⊗ b of x, y, z, w quaternions.
pub fn quat_mul(a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

fn normalise(q: [f32; 4]) -> [f32; 4] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if n > 0.0 && n.is_finite() {
        [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
    } else {
        // Keeps NaN visible to the finiteness check instead of inventing an orientation.
        [f32::NAN; 4]
    }
}

/// Rotation angle of a unit quaternion, radians in [0, π].
pub fn angle_of(q: [f32; 4]) -> f32 {
    let v = norm([q[0], q[1], q[2]]);
    2.0 * v.atan2(q[3].abs())
}

fn relative_angle(a: [f32; 4], b: [f32; 4]) -> f32 {
    angle_of(quat_mul(quat_conj(a), b))
}

fn axis_angle(v: [f32; 3]) -> [f32; 4] {
    let a = norm(v);
    if a < 1e-12 {
        return [0.5 * v[0], 0.5 * v[1], 0.5 * v[2], 1.0];
    }
    let s = (0.5 * a).sin() / a;
    [v[0] * s, v[1] * s, v[2] * s, (0.5 * a).cos()]
}

/// Unit quaternion of a rotation in representation `repr` (`v` holds its values).
///
/// `v` must hold [`rotation_len`]`(repr)` values, as the layout checked by [`layout`] gives.
pub fn to_quat(repr: RotationRepr, v: &[f32]) -> [f32; 4] {
    match repr {
        RotationRepr::AxisAngle => normalise(axis_angle([v[0], v[1], v[2]])),
        RotationRepr::EulerXyz => {
            // Extrinsic x, then y, then z: R = Rz Ry Rx.
            let qx = axis_angle([v[0], 0.0, 0.0]);
            let qy = axis_angle([0.0, v[1], 0.0]);
            let qz = axis_angle([0.0, 0.0, v[2]]);
            normalise(quat_mul(qz, quat_mul(qy, qx)))
        }
        RotationRepr::QuatXyzw => normalise([v[0], v[1], v[2], v[3]]),
        RotationRepr::Rot6d => rot6d_quat(v),
    }
}

/// The first two columns, Gram–Schmidt, third by cross product, then Shepperd's method.
fn rot6d_quat(v: &[f32]) -> [f32; 4] {
    let unit = |a: [f32; 3]| {
        let n = norm(a);
        [a[0] / n, a[1] / n, a[2] / n]
    };
    let b1 = unit([v[0], v[1], v[2]]);
    let a2 = [v[3], v[4], v[5]];
    let k = crate::kernels::geometry::dot(b1, a2);
    let b2 = unit([a2[0] - k * b1[0], a2[1] - k * b1[1], a2[2] - k * b1[2]]);
    let b3 = cross(b1, b2);
    // m[row][col] with columns b1, b2, b3.
    let m = [
        [b1[0], b2[0], b3[0]],
        [b1[1], b2[1], b3[1]],
        [b1[2], b2[2], b3[2]],
    ];
    normalise(quat_from_matrix(m))
}

/// Writes the orientation `q` in representation `repr` into `out` (for absolute holds).
///
/// `out` must hold [`rotation_len`]`(repr)` values.
pub fn from_quat(repr: RotationRepr, q: [f32; 4], out: &mut [f32]) {
    let [x, y, z, w] = q;
    match repr {
        RotationRepr::QuatXyzw => out[..4].copy_from_slice(&q),
        RotationRepr::AxisAngle => {
            let a = angle_of(q);
            let v = norm([x, y, z]);
            let s = if v < 1e-12 { 2.0 } else { a / v * w.signum() };
            out[..3].copy_from_slice(&[x * s, y * s, z * s]);
        }
        RotationRepr::EulerXyz => {
            let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
            let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
            let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
            out[..3].copy_from_slice(&[roll, pitch, yaw]);
        }
        RotationRepr::Rot6d => {
            let c1 = quat_rotate(q, [1.0, 0.0, 0.0]);
            let c2 = quat_rotate(q, [0.0, 1.0, 0.0]);
            out[..3].copy_from_slice(&c1);
            out[3..6].copy_from_slice(&c2);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::profile::libero_decoding;

    fn start() -> Start {
        Start {
            position: [0.4, 0.0, 0.3],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            gripper_closed: false,
            drift: Drift::default(),
        }
    }

    #[test]
    fn deltas_integrate_and_the_gripper_makes_grasp_and_release() {
        let dec = libero_decoding(DeltaFrame::Base, 0.0);
        #[rustfmt::skip]
        let chunk = [
            0.01, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0,
            0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
            0.0, 0.0, 0.02, 0.0, 0.0, 0.0, -1.0,
        ];
        let mut out = [Transition::ZERO; 3];
        assert_eq!(transitions(&chunk, 3, &dec, &start(), &mut out), Ok(3));
        assert_eq!(out.map(|t| t.act), [Act::Move, Act::Grasp, Act::Release]);
        assert!((out[1].after[0] - 0.42).abs() < 1e-6);
        assert!((out[2].after[2] - 0.32).abs() < 1e-6);
        assert_eq!(out[2].before, out[1].after);
    }

    #[test]
    fn ee_frame_deltas_follow_the_tool_as_it_turns() {
        let dec = libero_decoding(DeltaFrame::Ee, 0.0);
        let h = core::f32::consts::FRAC_PI_2;
        // Turn a quarter about z, then move along the tool's x: that is the base's y.
        #[rustfmt::skip]
        let chunk = [
            0.0, 0.0, 0.0, 0.0, 0.0, h, -1.0,
            0.1, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0,
        ];
        let mut out = [Transition::ZERO; 2];
        transitions(&chunk, 2, &dec, &start(), &mut out).unwrap();
        assert!((out[0].rotation_rad - h).abs() < 1e-5);
        let moved = crate::kernels::geometry::sub(out[1].after, out[1].before);
        assert!(
            moved[0].abs() < 1e-5 && (moved[1] - 0.1).abs() < 1e-5,
            "{moved:?}"
        );
    }

    #[test]
    fn the_drift_since_the_state_widens_every_segment_as_the_action_space_says() {
        let drift = Drift {
            position_m: 0.01,
            rotation_rad: 0.1,
        };
        let s = Start { drift, ..start() };
        #[rustfmt::skip]
        let chunk = [
            0.1, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0,
            0.1, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0,
        ];
        let mut out = [Transition::ZERO; 2];
        let base = libero_decoding(DeltaFrame::Base, 0.0);
        transitions(&chunk, 2, &base, &s, &mut out).unwrap();
        assert_eq!(
            out.map(|t| t.margin_m),
            [0.01, 0.01],
            "a shift, whatever the path"
        );
        let ee = libero_decoding(DeltaFrame::Ee, 0.0);
        transitions(&chunk, 2, &ee, &s, &mut out).unwrap();
        let m = out.map(|t| t.margin_m);
        assert!(
            (m[0] - 0.02).abs() < 1e-6 && (m[1] - 0.03).abs() < 1e-6,
            "{m:?}"
        );
        let mut abs = base;
        abs.action_space = ActionSpace::AbsoluteEe.into();
        #[rustfmt::skip]
        let poses = [
            0.5, 0.0, 0.3, 0.0, 0.0, 0.0, -1.0,
            0.6, 0.0, 0.3, 0.0, 0.0, 0.0, -1.0,
        ];
        transitions(&poses, 2, &abs, &s, &mut out).unwrap();
        assert_eq!(
            out.map(|t| (t.margin_m, t.length_margin_m, t.angle_margin_rad)),
            [(0.01, 0.01, 0.1), (0.0, 0.0, 0.0)],
            "only the first segment's start is uncertain"
        );
    }

    #[test]
    fn representations_round_trip() {
        let q = normalise([0.1, -0.3, 0.2, 0.9]);
        for repr in [
            RotationRepr::EulerXyz,
            RotationRepr::AxisAngle,
            RotationRepr::QuatXyzw,
            RotationRepr::Rot6d,
        ] {
            let mut v = [0.0f32; 6];
            from_quat(repr, q, &mut v);
            let back = to_quat(repr, &v);
            assert!(relative_angle(q, back) < 1e-3, "{repr:?}: {back:?}");
        }
    }

    #[test]
    fn joint_space_and_non_finite_rows_are_refused() {
        let mut dec = libero_decoding(DeltaFrame::Base, 0.0);
        let chunk = [f32::MAX, f32::MAX, 0.0, 0.0, 0.0, 0.0, -1.0];
        let mut out = [Transition::ZERO; 2];
        let mut s = start();
        s.position = [f32::MAX, f32::MAX, 0.0];
        assert_eq!(
            transitions(&chunk, 1, &dec, &s, &mut out),
            Err(TransitionError::NonFinite { row: 0 })
        );
        dec.action_space = ActionSpace::Joint.into();
        assert_eq!(
            transitions(&chunk, 1, &dec, &start(), &mut out),
            Err(TransitionError::JointSpace)
        );
    }
}
