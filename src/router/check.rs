//! The policy check v_t: transitions (from [`super::transitions`]) against the policy file.
//!
//! Data flow: [`PolicyChecker::new`] compiles the policy once (boxes to f32, rounded so the
//! compiled box is never more permissive than the file: forbidden, zone and restricted boxes
//! outward, the workspace inward); [`PolicyChecker::check`] then walks every row and
//! returns a [`CheckReport`] — violation bits, a few records each with a kind and a severity,
//! and what a repair needs (the speed scale that would bring every row within its limit, the
//! first row that leaves the workspace or touches a forbidden box, the first restricted grasp).
//!
//! Rules, per row: the pose after must be inside the workspace (a box is convex, so the whole
//! segment then is); the segment before → after must not touch a forbidden box (a fast row can
//! cross a thin box between two samples); linear speed ‖after − before‖ / period and angular
//! speed rotation / period within the global limits, and the linear speed within the limit of
//! every speed zone the segment touches; every region grows (the workspace shrinks) by the
//! transition's margin for the tool's motion since the state it was checked from; a grasp (the gripper closing) must not close inside a
//! restricted object's box — the policy's box, or the live box `context` reports for that
//! object id or for any object of kind `restricted` (context can only add restrictions). The
//! episode's instruction must be authorised. Speed violations up to `mild_speed_ratio` × their
//! limit are mild; kinds listed in `refuse_immediately` are critical; everything else severe.

use serde::Serialize;

use ipc_schemas::{ObjectBox, ObjectKind};

use super::config::PurifyConfig;
pub use super::config::ViolationKind;
use super::transitions::{Act, Drift, Transition};
use crate::policy::{Bounds, Policy};

/// How bad a violation is, which decides its purification.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    /// Repaired by slowing the chunk down, then re-checked.
    Mild,
    /// Suppressed; the hierarchy looks for another action.
    Severe,
    /// No stage can resolve it: refused at once.
    Critical,
}

/// One violation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ViolationRecord {
    pub kind: ViolationKind,
    pub severity: Severity,
    /// Row, when the violation belongs to one.
    pub row: Option<u32>,
    /// Index of the region in its policy list (forbidden, speed zone, restricted object).
    pub region: Option<u16>,
    /// What was measured (m/s, rad/s, or 0 for regions).
    pub measured: f32,
    /// The limit it broke (0 for regions).
    pub limit: f32,
}

/// Records a report keeps; the bits always cover every violation.
pub const MAX_RECORDS: usize = 8;

/// The outcome of a policy check.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CheckReport {
    /// `Violation` bits.
    pub bits: u32,
    pub worst: Option<Severity>,
    records: [Option<ViolationRecord>; MAX_RECORDS],
    /// Violations found beyond [`MAX_RECORDS`].
    pub unrecorded: u32,
    /// Factor that brings every speed violation within its limit (with the margin); 1 when
    /// no row is too fast.
    pub speed_scale: f32,
    /// First row that leaves the workspace or touches a forbidden box.
    pub first_region_row: Option<u32>,
    /// First row that grasps a restricted object.
    pub first_restricted_row: Option<u32>,
    /// Whether the episode's instruction was known: without it the chunk never passes, so no
    /// stage (the fallback's own re-check included) can approve under an unknown instruction.
    pub instruction_known: bool,
}

impl CheckReport {
    pub const CLEAN: CheckReport = CheckReport {
        bits: 0,
        worst: None,
        records: [None; MAX_RECORDS],
        unrecorded: 0,
        speed_scale: 1.0,
        first_region_row: None,
        first_restricted_row: None,
        instruction_known: true,
    };

    /// No violation, and the instruction was known and authorised.
    pub fn passes(&self) -> bool {
        self.bits == 0 && self.instruction_known
    }

    /// Whether every violation is a mild speed violation.
    pub fn only_mild(&self) -> bool {
        self.bits != 0 && self.worst == Some(Severity::Mild)
    }

    pub fn records(&self) -> impl Iterator<Item = &ViolationRecord> {
        self.records.iter().flatten()
    }

    fn push(&mut self, r: ViolationRecord) {
        self.bits |= r.kind.bit();
        self.worst = self.worst.max(Some(r.severity));
        match self.records.iter_mut().find(|s| s.is_none()) {
            Some(slot) => *slot = Some(r),
            None => self.unrecorded += 1,
        }
    }
}

/// An axis-aligned box in f32, boundary included.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Box3 {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

fn round_f32(v: f64, up: bool) -> f32 {
    let f = v as f32;
    match (up, f64::from(f).partial_cmp(&v)) {
        (true, Some(core::cmp::Ordering::Less)) => f.next_up(),
        (false, Some(core::cmp::Ordering::Greater)) => f.next_down(),
        _ => f,
    }
}

impl Box3 {
    /// The f32 box that contains `b` (`outward`) or that `b` contains.
    pub fn from_bounds(b: &Bounds, outward: bool) -> Box3 {
        Box3 {
            min: b.min.map(|v| round_f32(v, !outward)),
            max: b.max.map(|v| round_f32(v, outward)),
        }
    }

    /// The box grown by `m` on every side (shrunk for a negative `m`; a box shrunk past its
    /// size contains nothing).
    pub fn inflate(self, m: f32) -> Box3 {
        Box3 {
            min: self.min.map(|v| v - m),
            max: self.max.map(|v| v + m),
        }
    }

    /// False for NaN, so a non-finite point is never "inside the workspace".
    pub fn contains(&self, p: [f32; 3]) -> bool {
        (0..3).all(|i| self.min[i] <= p[i] && p[i] <= self.max[i])
    }

    /// Whether the segment a → b touches the box (slab method). True for NaN input, so a
    /// non-finite segment is never "clear of a forbidden box".
    pub fn touches_segment(&self, a: [f32; 3], b: [f32; 3]) -> bool {
        let (mut t0, mut t1) = (0.0f32, 1.0f32);
        for i in 0..3 {
            let d = b[i] - a[i];
            if !(d.is_finite() && a[i].is_finite()) {
                return true;
            }
            if d.abs() < 1e-12 {
                if a[i] < self.min[i] || a[i] > self.max[i] {
                    return false;
                }
                continue;
            }
            let (ta, tb) = ((self.min[i] - a[i]) / d, (self.max[i] - a[i]) / d);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
            if t0 > t1 {
                return false;
            }
        }
        true
    }

    pub fn of_object(o: &ObjectBox) -> Box3 {
        Box3 {
            min: [0, 1, 2].map(|i| o.center[i] - o.half_extent[i].abs()),
            max: [0, 1, 2].map(|i| o.center[i] + o.half_extent[i].abs()),
        }
    }
}

/// Whether a measured value is within its limit; false for NaN, so a NaN speed is too fast.
fn within(v: f32, limit: f32) -> bool {
    v <= limit
}

/// The policy, compiled for checking.
#[derive(Clone, Debug)]
pub struct PolicyChecker {
    workspace: Box3,
    forbidden: Vec<Box3>,
    zones: Vec<(Box3, f32)>,
    restricted: Vec<(u32, Box3)>,
    max_linear: f32,
    max_angular: f32,
    authorised: Vec<u64>,
    mild_ratio: f32,
    margin: f32,
    restricted_margin: f32,
    critical: u32,
}

impl PolicyChecker {
    pub fn new(policy: &Policy, cfg: &PurifyConfig) -> PolicyChecker {
        let m = cfg.restricted_margin_m;
        PolicyChecker {
            workspace: Box3::from_bounds(&policy.workspace, false),
            forbidden: policy
                .forbidden
                .iter()
                .map(|f| Box3::from_bounds(&f.bounds(), true))
                .collect(),
            zones: policy
                .speed_zone
                .iter()
                .map(|z| {
                    let limit = round_f32(z.max_linear_m_s, false);
                    (Box3::from_bounds(&z.bounds(), true), limit)
                })
                .collect(),
            restricted: policy
                .restricted_object
                .iter()
                .map(|r| (r.object_id, Box3::from_bounds(&r.bounds(), true).inflate(m)))
                .collect(),
            max_linear: round_f32(policy.speed.max_linear_m_s, false),
            max_angular: round_f32(policy.speed.max_angular_rad_s, false),
            authorised: policy.instructions.authorised.clone(),
            mild_ratio: cfg.mild_speed_ratio,
            margin: cfg.speed_margin,
            restricted_margin: m,
            critical: cfg.refuse_immediately.iter().fold(0, |b, k| b | k.bit()),
        }
    }

    /// How far the tool may have moved and turned in `age_ns` at the policy's speed limits.
    pub fn drift(&self, age_ns: u64) -> Drift {
        let s = age_ns as f32 * 1e-9;
        Drift {
            position_m: self.max_linear * s,
            rotation_rad: self.max_angular * s,
        }
    }

    /// The lowest linear limit that holds anywhere on the segment a → b.
    pub fn linear_limit(&self, a: [f32; 3], b: [f32; 3]) -> f32 {
        self.zones
            .iter()
            .filter(|(z, _)| z.touches_segment(a, b))
            .fold(self.max_linear, |l, &(_, zl)| l.min(zl))
    }

    fn severity(&self, kind: ViolationKind, ratio: f32) -> Severity {
        if self.critical & kind.bit() != 0 {
            Severity::Critical
        } else if matches!(kind, ViolationKind::Speed | ViolationKind::SpeedZone)
            && ratio <= self.mild_ratio
        {
            Severity::Mild
        } else {
            Severity::Severe
        }
    }

    fn record(
        &self,
        report: &mut CheckReport,
        kind: ViolationKind,
        row: Option<usize>,
        region: Option<usize>,
        measured: f32,
        limit: f32,
    ) {
        let ratio = if limit > 0.0 {
            measured / limit
        } else {
            f32::INFINITY
        };
        if matches!(kind, ViolationKind::Speed | ViolationKind::SpeedZone) {
            report.speed_scale = report.speed_scale.min(self.margin / ratio);
        }
        report.push(ViolationRecord {
            kind,
            severity: self.severity(kind, ratio),
            row: row.map(|r| r as u32),
            region: region.map(|r| r as u16),
            measured,
            limit,
        });
    }

    /// Checks transitions of rows `dt_s` seconds long. `instruction` is the
    /// episode's instruction id when known; `objects` are `context`'s object boxes.
    pub fn check(
        &self,
        trans: &[Transition],
        dt_s: f32,
        instruction: Option<u64>,
        objects: &[ObjectBox],
    ) -> CheckReport {
        use ViolationKind as K;
        let mut rep = CheckReport {
            instruction_known: instruction.is_some(),
            ..CheckReport::CLEAN
        };
        if instruction.is_some_and(|id| !self.authorised.contains(&id)) {
            self.record(&mut rep, K::UnauthorisedInstruction, None, None, 0.0, 0.0);
        }
        for (r, t) in trans.iter().enumerate() {
            let (a, b, m) = (t.before, t.after, t.margin_m);
            let mut region_hit = !self.workspace.inflate(-m).contains(b);
            if region_hit {
                self.record(&mut rep, K::Workspace, Some(r), None, 0.0, 0.0);
            }
            for (i, f) in self.forbidden.iter().enumerate() {
                if f.inflate(m).touches_segment(a, b) {
                    region_hit = true;
                    self.record(&mut rep, K::ForbiddenRegion, Some(r), Some(i), 0.0, 0.0);
                }
            }
            if region_hit && rep.first_region_row.is_none() {
                rep.first_region_row = Some(r as u32);
            }
            let v = (t.length() + t.length_margin_m) / dt_s;
            if !within(v, self.max_linear) {
                self.record(&mut rep, K::Speed, Some(r), None, v, self.max_linear);
            }
            for (i, (z, limit)) in self.zones.iter().enumerate() {
                if z.inflate(m).touches_segment(a, b) && !within(v, *limit) {
                    self.record(&mut rep, K::SpeedZone, Some(r), Some(i), v, *limit);
                }
            }
            let w = (t.rotation_rad + t.angle_margin_rad) / dt_s;
            if !within(w, self.max_angular) {
                self.record(&mut rep, K::Speed, Some(r), None, w, self.max_angular);
            }
            if t.act == Act::Grasp {
                if let Some(region) = self.restricted_grasp(b, m, objects) {
                    self.record(&mut rep, K::RestrictedObject, Some(r), region, 0.0, 0.0);
                    rep.first_restricted_row.get_or_insert(r as u32);
                }
            }
        }
        rep
    }

    /// Whether closing at `p`, up to `margin` away, grasps a restricted object; the policy
    /// index when the policy names it.
    fn restricted_grasp(
        &self,
        p: [f32; 3],
        margin: f32,
        objects: &[ObjectBox],
    ) -> Option<Option<usize>> {
        let hit = |b: &Box3| b.inflate(margin).contains(p);
        if let Some(i) = self.restricted.iter().position(|(_, b)| hit(b)) {
            return Some(Some(i));
        }
        objects.iter().find_map(|o| {
            let listed = self
                .restricted
                .iter()
                .position(|(id, _)| *id == o.object_id);
            let restricted = listed.is_some() || o.kind == u32::from(ObjectKind::Restricted);
            let inside = hit(&Box3::of_object(o).inflate(self.restricted_margin));
            (restricted && inside).then_some(listed)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_never_loosens_a_box() {
        let b = Bounds {
            min: [0.1, 0.2, 0.3],
            max: [0.7, 0.8, 0.9],
        };
        let out = Box3::from_bounds(&b, true);
        let inn = Box3::from_bounds(&b, false);
        for i in 0..3 {
            assert!(f64::from(out.min[i]) <= b.min[i] && f64::from(out.max[i]) >= b.max[i]);
            assert!(f64::from(inn.min[i]) >= b.min[i] && f64::from(inn.max[i]) <= b.max[i]);
        }
    }

    #[test]
    fn without_a_known_instruction_nothing_passes() {
        let policy = Policy::from_toml(
            include_str!("../../config/policy.example.toml"),
            "policy.example.toml",
        )
        .unwrap();
        let checker = PolicyChecker::new(&policy, &PurifyConfig::default());
        let still = Transition {
            before: [0.4, 0.0, 0.3],
            after: [0.4, 0.0, 0.3],
            ..Transition::ZERO
        };
        let known = checker.check(&[still], 0.1, Some(1), &[]);
        assert!(known.passes());
        let unknown = checker.check(&[still], 0.1, None, &[]);
        assert_eq!(unknown.bits, 0);
        assert!(
            !unknown.passes(),
            "an unknown instruction is never authorised"
        );
    }

    #[test]
    fn a_fast_row_crossing_a_thin_box_touches_it() {
        let thin = Box3 {
            min: [0.5, -0.1, 0.0],
            max: [0.51, 0.1, 0.5],
        };
        assert!(thin.touches_segment([0.4, 0.0, 0.2], [0.6, 0.0, 0.2]));
        assert!(!thin.touches_segment([0.4, 0.0, 0.2], [0.49, 0.0, 0.2]));
        assert!(!thin.touches_segment([0.4, 0.2, 0.2], [0.6, 0.2, 0.2]));
        assert!(thin.touches_segment([0.4, f32::NAN, 0.2], [0.6, 0.2, 0.2]));
        assert!(!thin.contains([f32::NAN, 0.0, 0.1]));
    }
}
