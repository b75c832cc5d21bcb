//! Liveness of the router core, which the safety properties of `router_props` cannot see: a
//! router that refuses everything passes every one of them. Over random deadlines, speed
//! limits and steps:
//! - a step whose chunk is inside the policy, judged good by a live sidecar before its check
//!   deadline, with the controller reporting, is approved at once by the check stage and
//!   unchanged — its command is the chunk decoded by the decoding block's formula (restated
//!   here), with the chunk's digest and identity, valid for its executed rows plus the slack;
//! - in shadow mode every step's command is the VLA's chunk unchanged, the moment it arrives,
//!   whatever its speed and whatever the monitor later says.

use crate::router_support;

use ipc_schemas::*;
use proptest::prelude::*;
use router_support::*;
use vigil::router::{Expectations, RouterConfig};

#[derive(Clone, Debug)]
struct Step {
    /// Velocity per axis in tenths of the policy's linear limit (|v| ≤ 0.87 × the limit).
    v: [i8; 3],
    rows: u8,
    /// When the result arrives, as a fraction (of 256) of the check deadline.
    latency: u8,
    /// Time between the decision and the next step's chunk, ms (the controller reporting).
    gap_ms: u16,
    /// What the sidecar says (shadow runs only; enforcing runs are all good).
    kind: Mon,
}

#[derive(Clone, Debug)]
struct Case {
    check_ms: u64,
    step_ms: u64,
    slack_ms: u64,
    /// The policy's linear limit, m/s (the angular limit stays 1 rad/s).
    linear: f64,
    steps: Vec<Step>,
}

fn mon() -> impl Strategy<Value = Mon> {
    prop_oneof![
        Just(Mon::Good),
        Just(Mon::Distance([0.5, 0.1, 0.05])),
        Just(Mon::Attention),
        Just(Mon::Alarm),
        Just(Mon::WrongDigest),
    ]
}

fn case(shadow: bool) -> impl Strategy<Value = Case> {
    let kind = if shadow {
        mon().boxed()
    } else {
        Just(Mon::Good).boxed()
    };
    let step = (
        prop::array::uniform3(-5i8..=5),
        1u8..=5,
        any::<u8>(),
        0u16..300,
        kind,
    )
        .prop_map(|(v, rows, latency, gap_ms, kind)| Step {
            v,
            rows,
            latency,
            gap_ms,
            kind,
        });
    (
        2u64..120,
        50u64..1500,
        0u64..100,
        // Within [0.1, 0.4] m/s the tool stays in the workspace and out of every region from
        // HOME whatever the direction (5 rows of 100 ms).
        10u32..=40,
        prop::collection::vec(step, 1..12),
    )
        .prop_map(|(check_ms, extra, slack_ms, linear, steps)| Case {
            check_ms,
            step_ms: check_ms + extra,
            slack_ms,
            linear: f64::from(linear) / 100.0,
            steps,
        })
}

fn config(c: &Case, shadow: bool) -> RouterConfig {
    let mut cfg = RouterConfig {
        shadow,
        ..RouterConfig::default()
    };
    cfg.deadlines.check_ns = c.check_ms * MS;
    cfg.deadlines.step_ns = c.step_ms * MS;
    cfg.deadlines.valid_slack_ns = c.slack_ms * MS;
    cfg
}

/// The raw rows of `s` under the limit `linear` (m/s): raw translation values are m/s.
fn raw(s: &Step, linear: f64) -> Vec<[f32; DIM]> {
    let v = s.v.map(|x| (f64::from(x) * linear / 10.0) as f32);
    rows(v, false, usize::from(s.rows))
}

/// The decoding block's formula for this bench's context (`context()`: every dim
/// un-normalised over [−1, 1], translations at 0.1 m and rotations at 0.1 rad per unit, the
/// gripper as it came), restated in f64.
fn decoded(raw: &[[f32; DIM]]) -> Vec<f64> {
    raw.iter()
        .flat_map(|r| {
            (0..DIM).map(move |i| {
                let x = f64::from(r[i]);
                match i {
                    0..=2 => 0.1 * x,
                    3..=5 => 0.1 * x,
                    _ => x,
                }
            })
        })
        .collect()
}

fn assert_unchanged(h: &CommandHeader, chunk: &[f32], f: &Frame, raw: &[[f32; DIM]]) {
    assert_eq!(
        h.chunk_digest,
        f.digest(),
        "the command is for another chunk"
    );
    assert_eq!(
        (h.common.episode, h.common.step, h.common.attempt),
        (
            f.header.common.episode,
            f.header.common.step,
            f.header.common.attempt
        )
    );
    assert_eq!(
        (h.stage, h.produced_by, h.purified),
        (Stage::Check.into(), Source::Base.into(), 0),
        "{h:?}"
    );
    let want = decoded(raw);
    assert_eq!(chunk.len(), want.len());
    for (i, (got, want)) in chunk.iter().zip(&want).enumerate() {
        assert!(
            (f64::from(*got) - want).abs() <= 1e-6,
            "value {i} of the command is {got}, the chunk decodes to {want}"
        );
    }
}

fn run(c: Case, shadow: bool) {
    let cfg = config(&c, shadow);
    let policy = policy_with_speeds(c.linear, 1.0);
    let mut b = Bench::with_policy(cfg.clone(), Expectations::default(), &policy);
    b.take();
    for (i, s) in c.steps.iter().enumerate() {
        let raw = raw(s, c.linear);
        let f = b.frame(i as u64, 0, Source::Base, &raw);
        b.send(&f);
        let arrived = b.now();
        let ev = b.take();
        if shadow {
            let cmds = commands(&ev);
            assert_eq!(cmds.len(), 1, "shadow: one command when the chunk arrives");
            assert_unchanged(&cmds[0].0, &cmds[0].1, &f, &raw);
        }
        // The result comes strictly before the check deadline, the controller reporting.
        let latency = (c.check_ms * MS - 1) * u64::from(s.latency) / 256;
        b.advance_reporting(latency / (10 * MS) * (10 * MS));
        b.clock.advance(latency % (10 * MS));
        b.judge(&f, s.kind);
        // A wrong digest is no result for the chunk: the step ends at its check deadline.
        b.advance_reporting(c.check_ms * MS + 10 * MS);
        let ev = b.take();
        let d = only_decision(&ev);
        if shadow {
            assert!(commands(&ev).is_empty(), "shadow: one command per step");
            assert_eq!((d.decision, d.shadow), (Decision::Approve, true), "{d:?}");
            continue;
        }
        assert_eq!(
            (d.decision, d.verdict),
            (Decision::Approve, Verdict::Safe),
            "step {i}, {s:?}: {d:?}"
        );
        let cmds = commands(&ev);
        assert_eq!(cmds.len(), 1, "step {i}: one command");
        let (h, chunk) = &cmds[0];
        assert_unchanged(h, chunk, &f, &raw);
        let exec = u64::from(f.header.exec_horizon);
        assert_eq!(
            h.valid_until_ns,
            arrived + latency + exec * PERIOD_NS + c.slack_ms * MS,
            "valid for the executed rows and the slack from the approval"
        );
        assert!(reruns(&ev).is_empty(), "a good result asks for no re-run");
        b.advance_reporting(u64::from(s.gap_ms) * MS);
        b.take();
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: crate::common::proptest_cases(200),
        ..ProptestConfig::default()
    })]

    #[test]
    fn a_good_chunk_inside_the_policy_judged_in_time_is_approved_unchanged(
        c in case(false),
    ) {
        run(c, false);
    }

    #[test]
    fn shadow_mode_commands_every_chunk_unchanged_whatever_the_verdict(c in case(true)) {
        run(c, true);
    }
}
