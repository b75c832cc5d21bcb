//! A verdict is a function of the frames, not of their arrival order: the simulator's frames
//! for a few `tiny` episodes at 200 Hz (robot states 5 ms apart, the rate at which a busy
//! machine's verdicts once differed from an idle one's), delivered in the order they were
//! published and then in many random interleavings of the streams — each stream in its own
//! order, each frame late by a random delay, the clock moving with the arrivals — give every
//! attempt the same result, bit for bit but for compute times. The router's decisions are one
//! of the streams: every few steps a re-run on a fresh observation, attempt 0 approved, so a
//! history that advanced without waiting for a decision (on the step's last attempt) or that
//! scored a later step before an earlier one would give other SAFE scores and lift medians.

use std::collections::BTreeMap;
use std::sync::Arc;

use ipc_schemas::*;
use proptest::prelude::*;

use super::*;
use crate::clock::ManualClock;
use crate::heads::Backend;
use crate::policy::Policy;
use crate::sidecar::models::{Models, SafeHead, ThresholdsFile};
use crate::sim::difficulty::FROZEN;
use crate::sim::profile::Profile;
use crate::sim::signals::{Draw, Generator, StepFrames};
use crate::sim::world::{advance, Episode, World};

/// One frame of one stream, with the time it was published.
#[derive(Clone)]
enum Sent {
    Context(Box<ContextHeader>),
    Robot(RobotStateHeader),
    Hidden(HiddenHeader, Vec<u8>),
    KVis(KVisHeader, Vec<u8>),
    QAct(QActHeader, Vec<u8>),
    Action(ActionHeader, Vec<u8>),
    Decision(DecisionHeader),
}

/// Every `RERUN_EVERY`th step is tried twice.
const RERUN_EVERY: u64 = 3;

/// The streams as published: `(stream, t_publish, frame)` in publish order.
fn published(episodes: u64) -> Vec<(usize, u64, Sent)> {
    published_with(episodes, 1)
}

/// The same with a robot state only every `robot_every` steps: a controller slower than the
/// VLA, whose each state settles several steps at once.
fn published_with(episodes: u64, robot_every: u64) -> Vec<(usize, u64, Sent)> {
    let policy = Policy::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/policy.example.toml"
    )))
    .expect("policy");
    let gen = Generator::new(
        Profile::by_name("tiny").expect("tiny"),
        FROZEN,
        5,
        false,
        &policy,
    )
    .expect("generator");
    const PERIOD: u64 = 5_000_000;
    let mut out = Vec::new();
    let mut t = 1_000_000_000;
    let mut f = StepFrames::default();
    for e in 0..episodes {
        let ep = Episode::draw(5, e, false, &gen.difficulty, &gen.violations);
        out.push((0, t, Sent::Context(Box::new(gen.context(&ep, t)))));
        let mut w = World::start(&ep);
        while !w.done(&ep) {
            t += PERIOD;
            if w.step.is_multiple_of(robot_every) {
                out.push((1, t, Sent::Robot(gen.robot_state(&w, t))));
            }
            gen.step_into(&ep, &w, Draw::FIRST, t, &mut f);
            let moves = f.moves.clone();
            push_attempt(&mut out, &f, t);
            if w.step % RERUN_EVERY == RERUN_EVERY - 1 {
                let fresh = Draw {
                    attempt: 1,
                    fresh_observation: true,
                    sampling: true,
                    sampling_seed: 5,
                };
                gen.step_into(&ep, &w, fresh, t, &mut f);
                push_attempt(&mut out, &f, t + PERIOD / 4);
            }
            let d = DecisionHeader {
                common: Common::new(Source::Base, e, w.step, 0),
                decision: Decision::Approve as u32,
                would_have: Decision::Approve as u32,
                verdict: Verdict::Safe as u32,
                ..Default::default()
            };
            out.push((40, t + PERIOD / 2, Sent::Decision(d)));
            advance(&ep, &mut w, &moves, &gen.difficulty);
        }
        t += PERIOD;
    }
    out
}

/// One attempt's VLA frames, published at `t`.
fn push_attempt(out: &mut Vec<(usize, u64, Sent)>, f: &StepFrames, t: u64) {
    for (h, p) in &f.hidden {
        out.push((2 + h.layer as usize, t, Sent::Hidden(*h, p.clone())));
    }
    for (h, p) in &f.k_vis {
        out.push((10 + h.layer as usize, t, Sent::KVis(*h, p.clone())));
    }
    for (h, p) in &f.q_act {
        out.push((20 + h.layer as usize, t, Sent::QAct(*h, p.clone())));
    }
    out.push((30, t, Sent::Action(f.action.0, f.action.1.clone())));
}

#[derive(Default)]
struct Collect(BTreeMap<(u64, u64, u32), MonitorHeader>);

impl ResultSink for Collect {
    fn result(&mut self, r: &MonitorHeader, _: Option<MapView<'_>>, _: Closed, _: Timing) {
        let mut m = *r;
        m.compute_ns = [0; 4];
        let c = m.common;
        assert!(self.0.insert((c.episode, c.step, c.attempt), m).is_none());
    }
}

/// Delivers `frames` (in the order given, each at its arrival time) to a fresh monitor with
/// the shipped `tiny` heads and thresholds; what is still open at the end expires.
fn deliver(frames: &[(u64, &Sent)]) -> Collect {
    deliver_then(frames, End::Expire)
}

/// How a delivery ends.
#[derive(Clone, Copy)]
enum End {
    /// Every deadline passes.
    Expire,
    /// The process exits ([`Monitor::flush`]).
    Flush,
}

fn deliver_then(frames: &[(u64, &Sent)], end: End) -> Collect {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("monitor-models/tiny");
    let models = Models::load(&dir, &Backend::Tract, Source::Base, SafeHead::Lstm).expect("models");
    let mut th = ThresholdsFile::load(&dir.join("thresholds.toml"), &models).expect("thresholds");
    // A window of lifts, so the attention trigger carries history too, and a bound near the
    // lifts' middle (1–2.5 here), so which lifts the window holds shows in the triggers.
    th.thresholds.lift_window = 3;
    th.thresholds.min_lift = 1.8;
    let clock = Arc::new(ManualClock::new(0));
    // Deadlines and capacity are not what this is about: a step is judged once its frames
    // are in, and frames up to 40 ms late at 200 Hz (decisions too) keep a dozen attempts
    // open at once.
    let settings = Settings {
        deadline_ns: Some(10_000_000_000),
        slots: 32,
        ..Settings::default()
    };
    let mut m = Monitor::new(models, th.thresholds, settings, clock.clone());
    let mut sink = Collect::default();
    for &(at, f) in frames {
        clock.set(at.max(clock.now_ns()));
        let frame = match f {
            Sent::Context(h) => Frame::Context(h, &[]),
            Sent::Robot(h) => Frame::RobotState(h, &[]),
            Sent::Hidden(h, p) => Frame::Hidden(h, p),
            Sent::KVis(h, p) => Frame::KVis(h, p),
            Sent::QAct(h, p) => Frame::QAct(h, p),
            Sent::Action(h, p) => Frame::Action(h, p),
            Sent::Decision(h) => Frame::Decision(h, &[]),
        };
        m.frame(frame, &mut sink);
        m.poll(&mut sink);
    }
    match end {
        End::Expire => {
            clock.advance(20_000_000_000);
            m.poll(&mut sink);
        }
        End::Flush => m.flush(&mut sink),
    }
    assert_eq!(m.waiting(), 0);
    sink
}

/// The frames as they arrive: each stream in its order, each frame `delay` late (at least as
/// late as the one before it on its stream), all streams merged by arrival — but the run's
/// first decision: until a router has decided once the sidecar cannot know one will, and
/// settles on attempt 0 (flagged) without waiting.
fn arrivals<'a>(sent: &'a [(usize, u64, Sent)], delays: &[u64]) -> Vec<(u64, &'a Sent)> {
    let mut last: BTreeMap<usize, u64> = BTreeMap::new();
    let first_decision = sent
        .iter()
        .position(|(_, _, f)| matches!(f, Sent::Decision(_)));
    let mut out: Vec<(u64, usize, &Sent)> = sent
        .iter()
        .enumerate()
        .map(|(i, (stream, t, f))| {
            let delay = if Some(i) == first_decision {
                0
            } else {
                delays[i % delays.len()]
            };
            let at = (t + delay).max(last.get(stream).copied().unwrap_or(0));
            last.insert(*stream, at);
            (at, i, f)
        })
        .collect();
    out.sort_by_key(|&(at, i, _)| (at, i));
    out.into_iter().map(|(at, _, f)| (at, f)).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    #[test]
    fn any_arrival_order_gives_every_attempt_the_same_result(
        delays in prop::collection::vec(0u64..40_000_000, 1..64),
    ) {
        same_in_any_order(&published(3), &delays)?;
    }

    #[test]
    fn any_arrival_order_with_a_slower_robot_gives_every_attempt_the_same_result(
        delays in prop::collection::vec(0u64..40_000_000, 1..64),
        robot_every in 2u64..4,
    ) {
        same_in_any_order(&published_with(3, robot_every), &delays)?;
    }
}

/// Every attempt's result from `sent` delivered `delays` late is the in-order delivery's.
fn same_in_any_order(sent: &[(usize, u64, Sent)], delays: &[u64]) -> Result<(), TestCaseError> {
    let in_order: Vec<(u64, &Sent)> = sent.iter().map(|(_, t, f)| (*t, f)).collect();
    let want = deliver(&in_order).0;
    prop_assert!(want.len() > 40, "{} attempts", want.len());
    prop_assert!(want.keys().any(|k| k.2 == 1), "re-runs");
    // In order, every decision is there before the next step: none falls back.
    prop_assert!(want
        .values()
        .all(|m| m.reasons & Reason::FEATURES_FALLBACK == 0));
    let got = deliver(&arrivals(sent, delays)).0;
    prop_assert_eq!(got.len(), want.len());
    for (k, w) in &want {
        let g = got.get(k);
        prop_assert!(
            g.is_some_and(|g| bytemuck::bytes_of(g) == bytemuck::bytes_of(w)),
            "{:?}: {:?}\nin order: {:?}",
            k,
            g,
            w
        );
    }
    Ok(())
}

/// `sent` in publish order, but for the frames `hold` gives another arrival time.
fn held(sent: &[(usize, u64, Sent)], hold: impl Fn(&Sent) -> Option<u64>) -> Vec<(u64, &Sent)> {
    let mut out: Vec<(u64, usize, &Sent)> = sent
        .iter()
        .enumerate()
        .map(|(i, (_, t, f))| (hold(f).unwrap_or(*t), i, f))
        .collect();
    out.sort_by_key(|&(at, i, _)| (at, i));
    out.into_iter().map(|(at, _, f)| (at, f)).collect()
}

/// The VLA's frames' (episode, step); None for robot states and decisions' other fields.
fn step_of(f: &Sent) -> (u64, u64) {
    let c = match f {
        Sent::Context(h) => h.common,
        Sent::Robot(h) => h.common,
        Sent::Hidden(h, _) => h.common,
        Sent::KVis(h, _) => h.common,
        Sent::QAct(h, _) => h.common,
        Sent::Action(h, _) => h.common,
        Sent::Decision(h) => h.common,
    };
    (c.episode, c.step)
}

/// Every attempt's result from `arrival` is the in-order delivery's of `sent`, bit for bit.
fn same_as_in_order(sent: &[(usize, u64, Sent)], arrival: &[(u64, &Sent)]) {
    same_as_in_order_then(sent, arrival, End::Expire)
}

fn same_as_in_order_then(sent: &[(usize, u64, Sent)], arrival: &[(u64, &Sent)], end: End) {
    let in_order: Vec<(u64, &Sent)> = sent.iter().map(|(_, t, f)| (*t, f)).collect();
    let want = deliver_then(&in_order, end).0;
    let got = deliver_then(arrival, end).0;
    // What these cases are about happened: the second episode's first steps were judged, each
    // with a lift (the window they must fill in step order).
    for step in 0..3 {
        let w = want.get(&(1, step, 0)).expect("a result for the step");
        assert!(
            w.valid & Validity::ATTENTION != 0,
            "step {step} has no lift"
        );
    }
    assert_eq!(got.len(), want.len());
    for (k, w) in &want {
        let g = got.get(k);
        assert!(
            g.is_some_and(|g| bytemuck::bytes_of(g) == bytemuck::bytes_of(w)),
            "{k:?}: {g:?}\nin order: {w:?}"
        );
    }
}

/// When the step after `(episode, step)`'s action was published.
fn action_at(sent: &[(usize, u64, Sent)], key: (u64, u64)) -> u64 {
    sent.iter()
        .find(|(_, _, f)| matches!(f, Sent::Action(..)) && step_of(f) == key)
        .map(|(_, t, _)| *t)
        .expect("the step's action")
}

/// The first episode's last step.
fn last_step(sent: &[(usize, u64, Sent)]) -> u64 {
    sent.iter()
        .filter(|(_, _, f)| matches!(f, Sent::Decision(_)) && step_of(f).0 == 0)
        .map(|(_, _, f)| step_of(f).1)
        .max()
        .expect("episode 0's steps")
}

/// An arrival that completes two waiting steps at once scores them in step order even when
/// the later step holds the lower slot: the second episode's first step opened while the
/// first episode's last step still held slot 0 (waiting for a late decision on the step before
/// it), its second step took slot 0 once that one finished. In slot order the second step
/// began the episode's lift window and the first became a stray (its lift missing from every
/// later window), a failure the random search above found once in CI. Here the arrival is the
/// episode's context, late.
#[test]
fn a_late_context_scores_the_steps_it_completes_in_step_order_whatever_their_slots() {
    let sent = published(2);
    let (second, third) = (action_at(&sent, (1, 1)), action_at(&sent, (1, 2)));
    let last = last_step(&sent);
    let late = held(&sent, |f| match f {
        Sent::Decision(_) if step_of(f) == (0, last - 1) => Some(second - 1),
        Sent::Context(_) if step_of(f).0 == 1 => Some(third + 1),
        _ => None,
    });
    same_as_in_order(&sent, &late);
}

/// The same with a robot state that settles two steps at once: the robot publishes more
/// slowly than the VLA (none for the second episode's first two steps).
#[test]
fn a_robot_state_scores_the_steps_it_settles_in_step_order_whatever_their_slots() {
    let mut sent = published(2);
    let second = action_at(&sent, (1, 1));
    let start = action_at(&sent, (1, 0));
    for _ in 0..2 {
        let i = sent
            .iter()
            .position(|(_, at, f)| matches!(f, Sent::Robot(_)) && *at >= start)
            .expect("a robot state");
        sent.remove(i);
    }
    let last = last_step(&sent);
    let late = held(&sent, |f| match f {
        Sent::Decision(_) if step_of(f) == (0, last - 1) => Some(second - 1),
        _ => None,
    });
    same_as_in_order(&sent, &late);
}

/// The exit judges what still waits in step order too: the second episode's first steps,
/// waiting for robot states that never come, the later step in the lower slot (as above) —
/// flushed in slot order, the later step began the lift window at the exit.
#[test]
fn the_exit_judges_the_steps_still_open_in_step_order_whatever_their_slots() {
    let all = published(2);
    let start = action_at(&all, (1, 0));
    let sent: Vec<(usize, u64, Sent)> = all
        .into_iter()
        .filter(|(_, t, f)| match f {
            Sent::Context(_) => true,
            Sent::Robot(_) => *t < start,
            _ => step_of(f).0 == 0 || step_of(f).1 <= 3,
        })
        .collect();
    let second = action_at(&sent, (1, 1));
    let last = last_step(&sent);
    let late = held(&sent, |f| match f {
        Sent::Decision(_) if step_of(f) == (0, last - 1) => Some(second - 1),
        _ => None,
    });
    same_as_in_order_then(&sent, &late, End::Flush);
}
