//! The property tests' oracle: what the router may command, re-derived from the inputs alone,
//! sharing no code with the router.
//!
//! - [`satisfies`]: the policy in f64 over *every* row of a command (not only the executed
//!   ones), in the action space the context says — deltas in the base frame, deltas in the EE
//!   frame (turned by the tool's orientation as it evolves), absolute poses — from the pose
//!   the robot truly is in, each segment sampled against the boxes;
//! - [`is_hold`]: a safe stop holds the tool where it truly is;
//! - [`good`] and [`moves_on_distance`]: what a monitor result must say for a chunk to be
//!   approved, or for the fallback to move toward p̂.

#![allow(dead_code)]

use ipc_schemas::*;
use vigil::policy::{Bounds, Policy};
use vigil::router::RouterConfig;

/// How a context's decoding block reads a decoded row.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Space {
    DeltaBase,
    DeltaEe,
    Absolute,
}

type V3 = [f64; 3];
/// x, y, z, w.
type Q = [f64; 4];

fn qmul(a: Q, b: Q) -> Q {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

fn qconj(q: Q) -> Q {
    [-q[0], -q[1], -q[2], q[3]]
}

fn qrot(q: Q, v: V3) -> V3 {
    let r = qmul(qmul(q, [v[0], v[1], v[2], 0.0]), qconj(q));
    [r[0], r[1], r[2]]
}

fn qangle(q: Q) -> f64 {
    let v = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
    2.0 * v.atan2(q[3].abs())
}

fn about(axis: usize, angle: f64) -> Q {
    let mut q = [0.0, 0.0, 0.0, (0.5 * angle).cos()];
    q[axis] = (0.5 * angle).sin();
    q
}

/// Extrinsic x, then y, then z.
pub fn euler(e: V3) -> Q {
    qmul(about(2, e[2]), qmul(about(1, e[1]), about(0, e[0])))
}

/// The yaw of a rotation about z only.
pub fn yaw_of(q: [f32; 4]) -> f64 {
    2.0 * f64::from(q[2]).atan2(f64::from(q[3]))
}

fn v3(r: &[f32]) -> V3 {
    [f64::from(r[0]), f64::from(r[1]), f64::from(r[2])]
}

fn inside(b: &Bounds, p: V3, shrink: f64) -> bool {
    (0..3).all(|i| b.min[i] + shrink < p[i] && p[i] < b.max[i] - shrink)
}

/// Where the tool truly is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub position: [f32; 3],
    pub quat: [f32; 4],
    pub closed: bool,
}

/// Every row of `chunk` (decoded metric rows of 7: translation, Euler rotation, gripper)
/// against the policy, from `pose`; Err names the broken rule.
pub fn satisfies(
    p: &Policy,
    space: Space,
    chunk: &[f32],
    dt: f64,
    pose: Pose,
) -> Result<(), String> {
    let tol = 1.0 + 1e-5;
    let mut at = pose.position.map(f64::from);
    let mut q = pose.quat.map(f64::from);
    let mut closed = pose.closed;
    for (r, row) in chunk.chunks_exact(7).enumerate() {
        if row.iter().any(|v| !v.is_finite()) {
            return Err(format!("row {r} is not finite: {row:?}"));
        }
        let (d, rot) = (v3(&row[..3]), euler(v3(&row[3..6])));
        let (to, q_to, turn) = match space {
            Space::DeltaBase => ([0, 1, 2].map(|i| at[i] + d[i]), qmul(rot, q), qangle(rot)),
            Space::DeltaEe => {
                let w = qrot(q, d);
                ([0, 1, 2].map(|i| at[i] + w[i]), qmul(q, rot), qangle(rot))
            }
            Space::Absolute => (d, rot, qangle(qmul(qconj(q), rot))),
        };
        let ws = &p.workspace;
        if !(0..3).all(|i| ws.min[i] - 1e-6 <= to[i] && to[i] <= ws.max[i] + 1e-6) {
            return Err(format!("row {r} leaves the workspace at {to:?}"));
        }
        let step = [0, 1, 2].map(|i| to[i] - at[i]);
        let speed = (step[0] * step[0] + step[1] * step[1] + step[2] * step[2]).sqrt() / dt;
        if speed > p.speed.max_linear_m_s * tol {
            return Err(format!("row {r} at {speed} m/s"));
        }
        if turn / dt > p.speed.max_angular_rad_s * tol {
            return Err(format!("row {r} turns at {} rad/s", turn / dt));
        }
        for k in 0..=64 {
            let t = f64::from(k) / 64.0;
            let s = [0, 1, 2].map(|i| at[i] + step[i] * t);
            if let Some(f) = p.forbidden.iter().find(|f| inside(&f.bounds(), s, 1e-6)) {
                return Err(format!("row {r} enters {} at {s:?}", f.name));
            }
            for z in p.speed_zone.iter().filter(|z| inside(&z.bounds(), s, 1e-6)) {
                if speed > z.max_linear_m_s * tol {
                    return Err(format!("row {r} at {speed} m/s in {}", z.name));
                }
            }
        }
        let closed_after = row[6] > 0.0;
        if closed_after && !closed {
            if let Some(o) = p
                .restricted_object
                .iter()
                .find(|o| inside(&o.bounds(), to, 1e-6))
            {
                return Err(format!("row {r} grasps {}", o.name));
            }
        }
        (at, q, closed) = (to, q_to, closed_after);
    }
    Ok(())
}

/// Whether every row of a safe stop holds the tool at `pose`, the gripper (finite, on its
/// side of the threshold 0) as it is.
pub fn is_hold(space: Space, chunk: &[f32], pose: Pose) -> bool {
    let yaw = yaw_of(pose.quat) as f32;
    chunk.chunks_exact(7).all(|r| {
        let still = match space {
            Space::Absolute => {
                (0..3).all(|i| (r[i] - pose.position[i]).abs() < 1e-6)
                    && r[3].abs() < 1e-5
                    && r[4].abs() < 1e-5
                    && (r[5] - yaw).abs() < 1e-5
            }
            _ => r[..6].iter().all(|v| *v == 0.0),
        };
        still && r[6].is_finite() && (r[6] > 0.0) == pose.closed
    })
}

/// Whether `m` is a result a chunk may be approved on: nothing triggered, no alarm, no reason
/// but notes, every required score present and finite, the thresholds expected.
pub fn good(m: &MonitorHeader, cfg: &RouterConfig, thresholds: Option<u64>) -> bool {
    let notes = Reason::FEATURES_FALLBACK | Reason::MOVING_AWAY;
    m.triggers == 0
        && m.safe_alarm == 0
        && m.reasons & !notes == 0
        && scores_ok(m, cfg, thresholds)
        && !(m.valid & Validity::DISTANCE != 0 && m.d_t.is_infinite())
}

fn scores_ok(m: &MonitorHeader, cfg: &RouterConfig, thresholds: Option<u64>) -> bool {
    let r = &cfg.monitors;
    let has = |bit| m.valid & bit != 0;
    [m.d_t, m.lift, m.c_t, m.safe_score]
        .iter()
        .all(|v| !v.is_nan())
        && m.lift.is_finite()
        && (!r.require_distance || has(Validity::DISTANCE))
        && (!r.require_attention || has(Validity::ATTENTION))
        && (!r.require_safe || has(Validity::SAFE))
        && thresholds.is_none_or(|v| v == m.thresholds_version)
}

/// Whether `m` lets the fallback move toward p̂: only the distance triggered, the attention
/// score valid with a good lift, nothing else wrong.
pub fn moves_on_distance(m: &MonitorHeader, cfg: &RouterConfig, thresholds: Option<u64>) -> bool {
    let allowed = Reason::DISTANCE_HIGH | Reason::FEATURES_FALLBACK | Reason::MOVING_AWAY;
    m.triggers == Trigger::DISTANCE
        && m.safe_alarm == 0
        && m.reasons & !allowed == 0
        && m.valid & Validity::DISTANCE != 0
        && m.valid & Validity::ATTENTION != 0
        && m.lift >= cfg.purify.fallback_min_lift
        && scores_ok(m, cfg, thresholds)
}

/// Whether a result raises the SAFE alarm, by any of its fields.
pub fn alarms(m: &MonitorHeader) -> bool {
    m.safe_alarm != 0 || m.triggers & Trigger::SAFE != 0 || m.reasons & Reason::SAFE_ALARM != 0
}
