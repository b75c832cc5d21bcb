//! Liveness of the router core (proptest): what it must let through. The safety properties
//! (`router_props.rs`) hold for a router that refuses everything; these fail it, and fail one
//! that delays, purifies or alters a chunk it should pass. Over varied deadlines, purification
//! settings, policy speeds, monitor requirements, thresholds versions, start poses and action
//! spaces, in episodes of several steps:
//! - enforcing: a base first chunk clearly inside the policy (speeds at most half the limits,
//!   every sampled point of its path 5 cm clear of every forbidden box and of the workspace's
//!   walls, a grasp only 5 cm clear of every restricted object), its robot state fresh, judged
//!   good by a live sidecar before the check deadline, is approved at once (at the result,
//!   or at the next robot report when the stream had not passed its capture): exactly one
//!   command, from the check stage and the base model, unpurified, with the chunk's digest and
//!   its rows decoded as the context says (0.1 m and 0.1 rad per unit, the gripper as sent),
//!   and the step's one decision is `approve`;
//! - shadow: every first chunk — inside the policy or not, judged good, triggered, alarmed or
//!   not judged at all — is commanded unchanged, flagged shadow, and its step decided once.

use crate::router_support::gen::*;
use crate::router_support::oracle::{Pose, Space};
use crate::router_support::*;

use ipc_schemas::*;
use proptest::prelude::*;
use vigil::policy::{Bounds, Policy};
use vigil::router::{Input, RouterConfig};

/// How far a clean chunk's path keeps from every region, m.
const CLEAR_M: f64 = 0.05;

/// What the sidecar says of a shadow step's chunk.
#[derive(Clone, Copy, Debug)]
enum Verdict {
    Good,
    Said(Mon),
    Silent,
}

#[derive(Clone, Debug)]
struct Step {
    spec: Spec,
    /// Capture → arrival, as a share of half the observation age allowed.
    capture: f64,
    /// Arrival → result, as a share of what the check deadline and the age leave.
    judge: f64,
    /// For shadow steps.
    verdict: Verdict,
}

fn verdict() -> impl Strategy<Value = Verdict> {
    prop_oneof![
        3 => Just(Verdict::Good),
        1 => Just(Verdict::Said(Mon::Distance([0.5, 0.1, 0.05]))),
        1 => Just(Verdict::Said(Mon::Attention)),
        1 => Just(Verdict::Said(Mon::Alarm)),
        1 => Just(Verdict::Said(Mon::WrongDigest)),
        1 => Just(Verdict::Silent),
    ]
}

/// A chunk the policy is meant to let through most of the time: slow (0.05 m/s per axis at
/// most, 0.5 rad/s about z), sometimes closing the gripper.
fn gentle() -> impl Strategy<Value = Spec> {
    (
        prop::array::uniform3(-1i8..=1),
        -1i8..=1,
        prop::option::weighted(0.2, 0u8..5),
        1u8..=5,
    )
        .prop_map(|(v, z_rate, close_at, rows)| Spec {
            v,
            z_rate,
            close_at,
            rows,
            exec: rows,
        })
}

/// Steps of a clean run (`gentle` chunks) or of a shadow run (any chunk).
fn step(clean: bool) -> impl Strategy<Value = Step> {
    let spec = if clean {
        gentle().boxed()
    } else {
        spec().boxed()
    };
    (spec, 0.0f64..1.0, 0.0f64..1.0, verdict()).prop_map(|(spec, capture, judge, verdict)| Step {
        spec,
        capture,
        judge,
        verdict,
    })
}

/// Where a clean run starts: a pose 5 cm clear of every region (home, and whichever others
/// are), in any orientation and action space.
fn clean_setup() -> impl Strategy<Value = Setup> {
    let example = policy();
    let clear: Vec<[f32; 3]> = POSES
        .iter()
        .copied()
        .filter(|p| clear_point(&example, p.map(f64::from)))
        .collect();
    assert!(clear.contains(&HOME), "home is not clear: {clear:?}");
    (
        prop::sample::select(clear),
        prop::sample::select(YAWS.to_vec()),
        prop_oneof![
            Just(Space::DeltaBase),
            Just(Space::DeltaEe),
            Just(Space::Absolute)
        ],
    )
}

/// Distance from `p` to the box `b` (0 inside it).
fn distance(b: &Bounds, p: [f64; 3]) -> f64 {
    let d: Vec<f64> = (0..3)
        .map(|i| (b.min[i] - p[i]).max(p[i] - b.max[i]).max(0.0))
        .collect();
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

fn inside(b: &Bounds, p: [f64; 3]) -> bool {
    (0..3).all(|i| b.min[i] <= p[i] && p[i] <= b.max[i])
}

/// Whether a point is clear of every forbidden box and well inside the workspace.
fn clear_point(p: &Policy, at: [f64; 3]) -> bool {
    let ws = &p.workspace;
    (0..3).all(|i| ws.min[i] + CLEAR_M <= at[i] && at[i] <= ws.max[i] - CLEAR_M)
        && p.forbidden
            .iter()
            .all(|f| distance(&f.bounds(), at) > CLEAR_M)
}

/// Whether decoded rows `chunk` (base-frame deltas or absolute positions, per `space`) are
/// clearly inside the policy from `pose`: a stricter test than the policy, so a router that
/// refuses such a chunk is wrong, whatever margins it keeps.
fn clearly_inside(
    p: &Policy,
    cfg: &RouterConfig,
    space: Space,
    chunk: &[[f32; DIM]],
    pose: Pose,
) -> bool {
    let dt = PERIOD_NS as f64 * 1e-9;
    let mut at = pose.position.map(f64::from);
    let mut yaw = crate::router_support::oracle::yaw_of(pose.quat);
    let mut closed = pose.closed;
    if !clear_point(p, at) {
        return false;
    }
    for row in chunk {
        // The rows turn about z only: deltas of yaw, or the absolute yaw.
        let d = [0, 1, 2].map(|i| f64::from(row[i]));
        let (to, yaw_to) = match space {
            Space::Absolute => (d, f64::from(row[5])),
            Space::DeltaBase => ([0, 1, 2].map(|i| at[i] + d[i]), yaw + f64::from(row[5])),
            Space::DeltaEe => {
                let (sin, cos) = yaw.sin_cos();
                let w = [cos * d[0] - sin * d[1], sin * d[0] + cos * d[1], d[2]];
                ([0, 1, 2].map(|i| at[i] + w[i]), yaw + f64::from(row[5]))
            }
        };
        // Half the limit, give or take f32 rounding.
        if (yaw_to - yaw).abs() / dt > 0.5 * p.speed.max_angular_rad_s * (1.0 + 1e-4) {
            return false;
        }
        let step = [0, 1, 2].map(|i| to[i] - at[i]);
        let speed = (step[0] * step[0] + step[1] * step[1] + step[2] * step[2]).sqrt() / dt;
        if speed > 0.5 * p.speed.max_linear_m_s * (1.0 + 1e-4) {
            return false;
        }
        for k in 0..=16 {
            let s = [0, 1, 2].map(|i| at[i] + step[i] * f64::from(k) / 16.0);
            if !clear_point(p, s) {
                return false;
            }
            for z in &p.speed_zone {
                let near = distance(&z.bounds(), s) <= CLEAR_M || inside(&z.bounds(), s);
                if near && speed > 0.5 * z.max_linear_m_s {
                    return false;
                }
            }
        }
        let closes = row[6] > 0.0 && !closed;
        let margin = CLEAR_M + f64::from(cfg.purify.restricted_margin_m);
        if closes
            && p.restricted_object
                .iter()
                .any(|o| distance(&o.bounds(), to) <= margin)
        {
            return false;
        }
        (at, yaw, closed) = (to, yaw_to, row[6] > 0.0);
    }
    true
}

/// Whether `ev` holds the decision of the step of `c`.
fn decided(ev: &[Event], c: &Common) -> bool {
    decisions(ev).iter().any(|r| {
        let h = r.to_header();
        (h.common.episode, h.common.step) == (c.episode, c.step)
    })
}

/// A chunk's rows as the context decodes them: 0.1 m and 0.1 rad per unit, the gripper as is.
fn decoded(chunk: &[[f32; DIM]]) -> Vec<[f32; DIM]> {
    chunk
        .iter()
        .map(|r| {
            let mut d = r.map(|v| v * 0.1);
            d[6] = r[6];
            d
        })
        .collect()
}

struct Case {
    b: Bench,
    cfg: RouterConfig,
    thresholds: Option<u64>,
    policy: Policy,
    space: Space,
    shadow: bool,
}

impl Case {
    fn pose(&self) -> Pose {
        Pose {
            position: self.b.tool,
            quat: self.b.quat,
            closed: self.b.closed,
        }
    }

    /// A result the configuration counts as good: every required score, the expected version.
    fn good(&self, f: &Frame) -> MonitorHeader {
        let mut m = monitor(f, Mon::Good);
        if self.cfg.monitors.require_safe {
            m.valid |= Validity::SAFE;
            m.safe_score = 0.1;
        }
        m.thresholds_version = self.thresholds.unwrap_or(0);
        m
    }

    /// One step: the first chunk captured, delivered after its share of the observation age,
    /// judged after its share of the check deadline; returns the step's outputs.
    fn step(&mut self, n: u64, s: &Step) -> Vec<Event> {
        let d = self.cfg.deadlines.clone();
        let mut rows = raw(&s.spec, self.space, self.pose());
        let shape = s.spec.clone();
        if !self.shadow
            && !clearly_inside(
                &self.policy,
                &self.cfg,
                self.space,
                &decoded(&rows),
                self.pose(),
            )
        {
            let still = Spec {
                v: [0; 3],
                z_rate: 0,
                close_at: None,
                ..shape
            };
            rows = raw(&still, self.space, self.pose());
        }
        self.b.robot_state();
        let mut f = self.b.frame(n, 0, Source::Base, &rows);
        f.header.exec_horizon = u32::from(s.spec.exec);
        if self.space == Space::Absolute {
            f.header.action_space = ActionSpace::AbsoluteEe.into();
        }
        let c = f.header.common;
        // Approved at the result, the observation must still be young enough: capture →
        // arrival takes up to half the age allowed, arrival → result the rest or the check
        // deadline, whichever ends first.
        let age = d.max_observation_age_ns;
        let latency = (s.capture * (age / 2) as f64) as u64 / MS * MS;
        self.b.advance_reporting(latency);
        self.b.send(&f);
        let budget = d.check_ns.min(age - latency).max(1);
        let judge = (s.judge * (budget - 1) as f64) as u64;
        self.b.clock.advance(judge);
        self.b.robot_state();
        let m = match (self.shadow, s.verdict) {
            (false, _) | (true, Verdict::Good) => Some(self.good(&f)),
            (true, Verdict::Said(kind)) => Some(monitor(&f, kind)),
            (true, Verdict::Silent) => None,
        };
        if let Some(m) = m {
            self.b.feed(Input::Monitor(&m));
        }
        // The controller keeps reporting (every millisecond) until the step is decided; a
        // silent sidecar's step ends at its deadline.
        let mut ev = self.b.take();
        let mut waited = 0;
        while !decided(&ev, &c) && waited <= d.step_ns {
            self.b.clock.advance(MS);
            waited += MS;
            self.b.robot_state();
            self.b.feed(Input::Tick);
            ev.extend(self.b.take());
        }
        // At once: at the result, or at the first report after it when the robot's stream
        // had not yet passed the chunk's capture (its state there was not final).
        assert!(
            self.shadow || waited <= MS,
            "a clean, judged chunk decided {} ms after its result",
            waited / MS
        );
        self.check(&f, &rows, &ev);
        ev
    }

    fn check(&self, f: &Frame, rows: &[[f32; DIM]], ev: &[Event]) {
        let c = f.header.common;
        let cmds: Vec<_> = commands(ev)
            .into_iter()
            .filter(|(h, _)| (h.common.episode, h.common.step) == (c.episode, c.step))
            .collect();
        let mode = if self.shadow { "shadow" } else { "enforcing" };
        assert_eq!(
            cmds.len(),
            1,
            "{mode}: {} commands for {f:?}: {ev:?}",
            cmds.len()
        );
        let (h, chunk) = &cmds[0];
        assert_eq!(
            (h.stage, h.produced_by, h.purified, h.common.attempt),
            (Stage::Check.into(), Source::Base.into(), 0, 0),
            "{mode}: not the VLA's chunk as it came: {h:?}"
        );
        assert_eq!(h.chunk_digest, f.digest(), "{mode}: {h:?}");
        assert_eq!(
            h.flags & CommandFlags::SHADOW != 0,
            self.shadow,
            "{mode}: {h:?}"
        );
        let want = decoded(rows);
        let got: Vec<&[f32]> = chunk.chunks_exact(DIM).collect();
        assert_eq!(got.len(), want.len(), "{mode}: rows of {h:?}");
        for (g, w) in got.iter().zip(&want) {
            let same = g
                .iter()
                .zip(w)
                .all(|(a, b)| (a - b).abs() <= 1e-6 * (1.0 + b.abs()));
            assert!(
                same,
                "{mode}: the command's row {g:?} is not the chunk's {w:?}"
            );
        }
        let decided: Vec<_> = decisions(ev)
            .into_iter()
            .filter(|r| {
                let h = r.to_header();
                (h.common.episode, h.common.step) == (c.episode, c.step)
            })
            .collect();
        assert_eq!(decided.len(), 1, "{mode}: decisions {decided:?}");
        if !self.shadow {
            assert_eq!(
                decided[0].to_header().decision,
                u32::from(Decision::Approve),
                "a clean, judged chunk not approved: {:?}",
                decided[0]
            );
        }
    }
}

fn run(
    episodes: Vec<Vec<Step>>,
    (pose, yaw, space): Setup,
    (mut cfg, thresholds, linear): Config,
    shadow: bool,
) {
    cfg.shadow = shadow;
    let (b, policy) = bench_for(&cfg, thresholds, linear, pose, yaw);
    let mut case = Case {
        b,
        cfg,
        thresholds,
        policy,
        space,
        shadow,
    };
    for (e, steps) in episodes.iter().enumerate() {
        let episode = 1 + e as u64;
        if e > 0 {
            case.b.start_episode(episode, 2);
        }
        for source in [Source::Base, Source::Strong] {
            let c = context_for(episode, source, space, false);
            case.b.feed(Input::Context {
                header: &c,
                payload: &[],
            });
        }
        case.b.take();
        for (n, s) in steps.iter().enumerate() {
            case.step(n as u64, s);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: crate::common::proptest_cases(300),
        ..ProptestConfig::default()
    })]

    #[test]
    fn a_clean_chunk_judged_good_in_time_is_approved_as_it_came(
        episodes in prop::collection::vec(prop::collection::vec(step(true), 1..6), 1..3),
        setup in clean_setup(),
        config in configs(),
    ) {
        run(episodes, setup, config, false);
    }

    #[test]
    fn shadow_mode_commands_every_first_chunk_unchanged(
        episodes in prop::collection::vec(prop::collection::vec(step(false), 1..6), 1..3),
        setup in setup(),
        config in configs(),
    ) {
        run(episodes, setup, config, true);
    }
}
