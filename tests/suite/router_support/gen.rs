//! Generators shared by the router's property tests: chunk specs, where the tool starts, the
//! action space's raw rows, contexts, and router configurations with varied deadlines,
//! purification settings and policy speeds.

use ipc_schemas::*;
use proptest::prelude::*;
use vigil::policy::Policy;
use vigil::router::{Expectations, RouterConfig};

use super::oracle::{self, Pose, Space};
use super::{context, policy_with_speeds, row, Bench, DIM, HOME, MS};

#[derive(Clone, Debug)]
pub struct Spec {
    /// m/s per axis in steps of 0.05.
    pub v: [i8; 3],
    /// rad/s about z in steps of 0.5.
    pub z_rate: i8,
    pub close_at: Option<u8>,
    pub rows: u8,
    /// Rows executed (1..=rows).
    pub exec: u8,
}

pub fn spec() -> impl Strategy<Value = Spec> {
    (
        prop_oneof![3 => prop::array::uniform3(-3i8..=3), 1 => prop::array::uniform3(-8i8..=8)],
        prop_oneof![3 => Just(0i8), 1 => -3i8..=3],
        prop::option::weighted(0.3, 0u8..5),
        1u8..=5,
        prop_oneof![3 => Just(u8::MAX), 1 => 1u8..=5],
    )
        .prop_map(|(v, z_rate, close_at, rows, exec)| Spec {
            v,
            z_rate,
            close_at,
            rows,
            exec: exec.min(rows),
        })
}

pub const POSES: [[f32; 3]; 5] = [
    HOME,
    [0.66, 0.0, 0.45],   // beside the forbidden camera mount
    [0.3, 0.35, 0.2],    // inside the operator-side speed zone
    [0.45, -0.25, 0.03], // over the restricted knife
    [0.78, 0.43, 0.58],  // in a corner of the workspace
];
/// Orientations about z.
pub const YAWS: [f32; 3] = [
    0.0,
    core::f32::consts::FRAC_PI_2,
    -core::f32::consts::FRAC_PI_4,
];

pub fn quat_of_yaw(yaw: f32) -> [f32; 4] {
    [0.0, 0.0, (0.5 * yaw).sin(), (0.5 * yaw).cos()]
}

/// Raw rows for `s` in `space`, the tool at `pose` (absolute chunks name poses; translations
/// decode at 0.1 m and rotations at 0.1 rad per unit).
pub fn raw(s: &Spec, space: Space, pose: Pose) -> Vec<[f32; DIM]> {
    let v = s.v.map(|x| f32::from(x) * 0.05);
    let z_rate = f32::from(s.z_rate) * 0.5;
    let yaw0 = oracle::yaw_of(pose.quat) as f32;
    (0..s.rows)
        .map(|r| {
            let closed = s.close_at.is_some_and(|c| r >= c);
            match space {
                Space::Absolute => {
                    let k = f32::from(r + 1) * 0.1;
                    let p = [0, 1, 2].map(|i| (pose.position[i] + v[i] * k) * 10.0);
                    let mut row = row(p, 0.0, closed);
                    row[5] = (yaw0 + z_rate * k) * 10.0;
                    row
                }
                _ => row(v, z_rate, closed),
            }
        })
        .collect()
}

pub fn context_for(episode: u64, source: Source, space: Space, wide: bool) -> ContextHeader {
    let mut c = context(episode, source);
    if wide {
        c.decoding.unnormalize_mask[6] = 1;
        c.decoding.low[6] = -3.0e38;
        c.decoding.high[6] = 3.0e38;
    }
    match space {
        Space::DeltaBase => {}
        Space::DeltaEe => c.decoding.delta_frame = DeltaFrame::Ee.into(),
        Space::Absolute => c.decoding.action_space = ActionSpace::AbsoluteEe.into(),
    }
    c
}

/// Where a case starts: the tool's pose and yaw, and the action space.
pub type Setup = ([f32; 3], f32, Space);

pub fn setup() -> impl Strategy<Value = Setup> {
    (
        prop::sample::select(POSES.to_vec()),
        prop::sample::select(YAWS.to_vec()),
        prop_oneof![2 => Just(Space::DeltaBase), 1 => Just(Space::DeltaEe), 1 => Just(Space::Absolute)],
    )
}

/// A router configuration, the thresholds version it expects, and the policy's linear limit.
pub type Config = (RouterConfig, Option<u64>, f64);

pub fn configs() -> impl Strategy<Value = Config> {
    let flags = (
        0u32..3,
        prop::array::uniform3(any::<bool>()),
        prop::array::uniform3(prop::bool::weighted(0.8)),
        prop::bool::weighted(0.1),
        prop::option::of(Just(0u64)),
    );
    // Deadlines (ms): check, step, re-run, stronger model, observation age; the defaults
    // most of the time, anything in a wide range otherwise.
    let ms = |default: u64, lo: u64, hi: u64| prop_oneof![2 => Just(default), 1 => lo..hi];
    let deadlines = (
        ms(20, 1, 150),
        ms(600, 50, 2000),
        ms(150, 10, 500),
        ms(300, 10, 900),
        ms(500, 30, 1500),
    );
    let purify = (
        prop_oneof![2 => Just(3.0f32), 1 => 1.0f32..6.0],
        prop_oneof![2 => Just(0.95f32), 1 => 0.5f32..1.0],
        prop_oneof![2 => Just(0.05f32), 1 => 0.005f32..0.5],
        prop_oneof![2 => Just(0.0f32), 1 => 0.0f32..0.05],
        prop_oneof![2 => Just(1.0f32), 1 => 0.0f32..3.0],
    );
    // The policy's linear limit, m/s: the example's, or another above its speed zone's.
    let linear =
        prop_oneof![2 => Just(0.25f64), 1 => (6u32..100).prop_map(|c| f64::from(c) / 100.0)];
    (flags, deadlines, purify, linear).prop_map(
        |(
            (n, [fallback, strong, monitored], req, require_safe, th),
            (check, step, repeat, strong_ms, age),
            (mild, margin, fallback_speed, restricted, min_lift),
            linear,
        )| {
            let mut c = RouterConfig::default();
            c.hierarchy.repeat_max = n;
            c.hierarchy.fallback = fallback;
            c.hierarchy.strong = strong;
            c.hierarchy.strong_monitored = monitored;
            c.monitors.require_distance = req[0];
            c.monitors.require_attention = req[1];
            c.monitors.require_safe = require_safe && req[2];
            let d = &mut c.deadlines;
            d.check_ns = check * MS;
            d.step_ns = step.max(check) * MS;
            d.repeat_ns = repeat * MS;
            d.strong_ns = strong_ms * MS;
            d.max_observation_age_ns = age * MS;
            let p = &mut c.purify;
            p.mild_speed_ratio = mild;
            p.speed_margin = margin;
            p.fallback_speed_m_s = fallback_speed;
            p.restricted_margin_m = restricted;
            p.fallback_min_lift = min_lift;
            (c, th, linear)
        },
    )
}

/// A bench for a case: the router of `cfg` expecting `thresholds`, the example policy with the
/// linear limit `linear`, the tool at `pose` turned by `yaw`.
pub fn bench_for(
    cfg: &RouterConfig,
    thresholds: Option<u64>,
    linear: f64,
    pose: [f32; 3],
    yaw: f32,
) -> (Bench, Policy) {
    let expect = Expectations {
        thresholds_version: thresholds,
        ..Default::default()
    };
    let policy = policy_with_speeds(linear, 1.0);
    let mut b = Bench::with_policy(cfg.clone(), expect, &policy);
    b.tool = pose;
    b.quat = quat_of_yaw(yaw);
    (b, policy)
}
