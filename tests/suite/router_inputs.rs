//! Inputs that arrive on their own schedule: robot states (future, stale, at 1 kHz), episodes
//! (start, end, revisited), and frames that must not open or supersede a step.

use crate::router_support;

use ipc_schemas::*;
use router_support::*;
use vigil::router::{Input, RouterConfig};

fn no_repeat() -> RouterConfig {
    let mut c = RouterConfig::default();
    c.hierarchy.repeat_max = 0;
    c
}

/// A robot state at `position` stamped `t_capture_ns` (a lie when it is not now).
fn robot_state_at(b: &mut Bench, position: [f32; 3], t_capture_ns: u64) {
    let mut common = Common::new(Source::None, 0, 0, 0);
    common.t_capture_ns = t_capture_ns;
    let h = RobotStateHeader {
        common,
        t_state_ns: t_capture_ns,
        ee_pose: Pose {
            position,
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        },
        gripper: 0.08,
        ..Default::default()
    };
    b.feed(Input::RobotState(&h));
}

/// Where the executed rows of a delta command take the tool from `from`.
fn end_x(h: &CommandHeader, chunk: &[f32], from: f32) -> f32 {
    from + chunk
        .chunks_exact(DIM)
        .take(h.exec_horizon as usize)
        .map(|r| r[0])
        .sum::<f32>()
}

#[test]
fn a_robot_state_from_the_future_is_rejected_and_never_becomes_the_pose() {
    let mut b = Bench::new(no_repeat());
    robot_state_at(&mut b, HOME, u64::MAX);
    assert_eq!(b.router.counters().rejected, 1);
    // The tool is really beside the camera mount; the chunk would enter it.
    b.tool = [0.65, 0.0, 0.45];
    b.first(&rows([0.2, 0.0, 0.0], false, ROWS), Mon::Good);
    let ev = b.take();
    let (h, chunk) = &commands(&ev)[0];
    assert_eq!(h.stage, u32::from(Stage::Fallback));
    let x = end_x(h, chunk, 0.65);
    assert!(
        x < 0.70,
        "repaired from the real pose, short of the box: {x}"
    );
}

#[test]
fn the_fallback_needs_a_robot_state_within_tolerance_of_now() {
    let mut c = RouterConfig::default();
    c.hierarchy.repeat_max = 1;
    let mut b = Bench::new(c);
    b.tool = [0.65, 0.0, 0.45];
    b.first(&rows([0.2, 0.0, 0.0], false, ROWS), Mon::Good);
    // The re-run is lost; when the fallback runs the last robot state is 150 ms old.
    b.advance(150 * MS);
    let ev = b.take();
    assert!(
        commands(&ev).is_empty(),
        "a proposal from a pose 150 ms old: {ev:#?}"
    );
    assert_eq!(
        reruns(&ev).last().map(|r| r.common.source),
        Some(Source::Strong.into())
    );
}

#[test]
fn a_stale_robot_state_that_arrives_last_is_refused_and_changes_nothing() {
    // A stream is kept in its own order (the one matching rule, `vigil::timeline`): a state
    // delivered late, older than one already filed, is refused, and the pose a command starts
    // from stays the newest one. The same step with and without it commands the same.
    let run = |late: bool| {
        let mut b = Bench::new(no_repeat());
        b.tool = [0.65, 0.0, 0.45];
        let f = b.frame(0, 0, Source::Base, &rows([0.2, 0.0, 0.0], false, ROWS));
        b.send(&f);
        if late {
            // A state from a second ago, at another pose.
            let old = b.now() - 1_000 * MS;
            robot_state_at(&mut b, HOME, old);
        }
        b.judge(&f, Mon::Good);
        let ev = b.take();
        (commands(&ev), b.router.counters().rejected)
    };
    let (without, rejected) = run(false);
    let (with, rejected_late) = run(true);
    assert!(
        without
            .iter()
            .any(|(h, _)| h.stage == u32::from(Stage::Fallback)),
        "the fallback runs from the current pose: {without:#?}"
    );
    assert_eq!(rejected_late, rejected + 1, "the late state is refused");
    assert_eq!(with.len(), without.len());
    for ((a, ca), (b, cb)) in with.iter().zip(&without) {
        assert_eq!((a.stage, a.chunk_digest, ca), (b.stage, b.chunk_digest, cb));
    }
}

#[test]
fn a_safe_stop_is_not_computed_from_a_stale_pose() {
    let mut b = Bench::new(RouterConfig::default());
    b.first(&rows([0.1, 0.0, 0.0], false, ROWS), Mon::Attention);
    // Nothing more arrives; the step runs out of time 600 ms after its last robot state.
    b.advance(600 * MS);
    let ev = b.take();
    let d = only_decision(&ev);
    assert_eq!((d.decision, d.commanded), (Decision::Refuse, false));
    assert!(commands(&ev).is_empty(), "{ev:#?}");
    assert_eq!(b.router.counters().holds_unavailable, 1);
}

#[test]
fn at_a_1_khz_controller_the_state_at_capture_is_still_there_when_the_chunk_arrives() {
    let mut b = Bench::new(RouterConfig::default());
    // The controller's report at the camera's capture, then the chunk captured then.
    b.robot_state();
    let f = b.frame(0, 0, Source::Base, &rows([0.1, 0.0, 0.0], false, ROWS));
    // The VLA takes 120 ms; the controller reports every millisecond meanwhile.
    for _ in 0..120 {
        b.clock.advance(MS);
        b.robot_state();
    }
    b.arrive(&f);
    b.judge(&f, Mon::Good);
    let ev = b.take();
    let d = only_decision(&ev);
    assert_eq!(d.decision, Decision::Approve, "{:#x}", d.reasons);
}

fn end_episode(b: &mut Bench, episode: u64) {
    let end = EpisodeHeader {
        common: Common::new(Source::None, episode, 0, 0),
        event: EpisodeEvent::End.into(),
        outcome: Outcome::Unknown.into(),
        judged_by: Judge::Operator.into(),
        ..Default::default()
    };
    b.feed(Input::Episode(&end));
}

fn moving() -> Vec<[f32; DIM]> {
    rows([0.1, 0.0, 0.0], false, ROWS)
}

#[test]
fn a_step_revisited_after_another_episode_gets_no_second_decision() {
    let mut b = Bench::new(RouterConfig::default());
    b.attempt(5, 0, Source::Base, &moving(), Mon::Good);
    b.start_episode(2, 1);
    b.first(&moving(), Mon::Good);
    b.start_episode(1, 1);
    b.attempt(5, 0, Source::Base, &moving(), Mon::Good);
    b.attempt(4, 0, Source::Base, &moving(), Mon::Good);
    let ev = b.take();
    let d: Vec<_> = decisions(&ev).iter().map(|d| (d.episode, d.step)).collect();
    assert_eq!(d, [(1, 5), (2, 0)], "{ev:#?}");
    assert_eq!(commands(&ev).len(), 2);
    b.attempt(6, 0, Source::Base, &moving(), Mon::Good);
    assert_eq!(only_decision(&b.take()).step, 6, "later steps still begin");
}

#[test]
fn only_the_started_episode_begins_steps() {
    let mut b = Bench::new(RouterConfig::default());
    // Episode 3 was never started.
    b.episode = 3;
    b.first(&moving(), Mon::Good);
    assert!(b.take().is_empty());
    // Episode 1 ended.
    b.episode = 1;
    end_episode(&mut b, 1);
    b.first(&moving(), Mon::Good);
    assert!(b.take().is_empty());
    assert_eq!(b.router.counters().not_started, 2);
}

#[test]
fn a_step_in_progress_ends_in_a_safe_stop_when_its_episode_ends_or_another_starts() {
    let mut b = Bench::new(RouterConfig::default());
    b.first(&moving(), Mon::Attention);
    b.take();
    end_episode(&mut b, 1);
    let ev = b.take();
    let d = only_decision(&ev);
    assert_eq!(
        (d.step, d.decision, d.latched),
        (0, Decision::Refuse, false)
    );
    assert_eq!(trail(&d).last().map(|t| t.1), Some(StageOutcome::Failed));
    assert_eq!(commands(&ev)[0].0.stage, u32::from(Stage::Refuse), "a hold");

    b.start_episode(2, 1);
    b.first(&moving(), Mon::Attention);
    b.take();
    b.start_episode(3, 1);
    let d = only_decision(&b.take());
    assert_eq!((d.episode, d.decision), (2, Decision::Refuse));
    // A re-run answer of the ended step belongs to nobody.
    b.episode = 2;
    b.attempt(0, 1, Source::Base, &moving(), Mon::Good);
    assert!(commands(&b.take()).is_empty());
}

/// A delta chunk of five 100 ms rows at 0.09 m/s along x: 4.5 cm.
fn creep() -> Vec<[f32; DIM]> {
    rows([0.09, 0.0, 0.0], false, ROWS)
}

#[test]
fn an_observation_older_than_the_cap_is_never_approved() {
    let mut b = Bench::new(RouterConfig::default());
    b.robot_state();
    let f = b.frame(0, 0, Source::Base, &moving());
    b.advance_reporting(600 * MS);
    b.send(&f);
    b.judge(&f, Mon::Good);
    let ev = b.take();
    assert!(
        commands(&ev).is_empty(),
        "a 600 ms old observation: {ev:#?}"
    );
    assert_eq!(reruns(&ev).len(), 1);
}

/// No stage after the check: a chunk the check refuses ends its step at once.
fn check_only() -> RouterConfig {
    let mut c = no_repeat();
    c.hierarchy.fallback = false;
    c.hierarchy.strong = false;
    c
}

/// Judges `f` good: the step's only decision approves it, or refuses it for the camera mount.
fn judged_good(b: &mut Bench, f: &Frame, approved: bool) {
    b.judge(f, Mon::Good);
    let d = only_decision(&b.take());
    if approved {
        assert_eq!(d.decision, Decision::Approve, "{d:?}");
    } else {
        assert_ne!(d.decision, Decision::Approve, "{d:?}");
        assert_ne!(d.violations & Violation::FORBIDDEN_REGION, 0, "{d:?}");
    }
}

#[test]
fn the_check_allows_for_the_motion_since_the_last_robot_state() {
    // 5 mm short of the camera mount (x from 0.70) as of the last state: approved when that
    // state is fresh; 40 ms old, the tool may have moved 0.25 m/s × 40 ms = 1 cm since.
    for (age_ms, approved) in [(0, true), (40, false)] {
        let mut b = Bench::new(check_only());
        b.tool = [0.65, 0.0, 0.45];
        b.robot_state();
        let f = b.frame(0, 0, Source::Base, &creep());
        b.clock.advance(age_ms * MS);
        b.arrive(&f);
        judged_good(&mut b, &f, approved);
    }
}

#[test]
fn the_check_starts_from_where_the_robot_is_now_not_where_it_was_at_capture() {
    // The VLA takes 300 ms; meanwhile the arm stays (approved) or moves on at 0.2 m/s to
    // x = 0.66, from where the chunk ends inside the camera mount (refused).
    for (now_at, approved) in [(0.60, true), (0.66, false)] {
        let mut b = Bench::new(check_only());
        b.tool = [0.60, 0.0, 0.45];
        b.robot_state();
        let f = b.frame(0, 0, Source::Base, &creep());
        b.advance_reporting(290 * MS);
        b.clock.advance(10 * MS);
        b.tool = [now_at, 0.0, 0.45];
        b.send(&f);
        judged_good(&mut b, &f, approved);
    }
}

#[test]
fn a_rejected_first_chunk_neither_begins_nor_supersedes_a_step() {
    let mut b = Bench::new(RouterConfig::default());
    b.first(&moving(), Mon::Attention);
    assert_eq!(reruns(&b.take()).len(), 1, "step 0 waits for its re-run");
    // Step 1's first chunk, on the stronger model's service: a lie about its source.
    let f = b.frame(1, 0, Source::Base, &moving());
    b.robot_state();
    b.feed(Input::Action {
        service: Source::Strong,
        header: &f.header,
        payload: &f.payload,
    });
    // And one whose payload is not finite.
    let mut bad = b.frame(1, 0, Source::Base, &moving());
    bad.payload[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    b.send(&bad);
    assert!(b.take().is_empty(), "step 0 is still in progress");
    assert_eq!(b.router.counters().rejected, 2);
    b.attempt(0, 1, Source::Base, &moving(), Mon::Good);
    assert_eq!(only_decision(&b.take()).decision, Decision::Repeat);
    // The genuine chunk of step 1 then begins it.
    b.send(&f);
    b.judge(&f, Mon::Good);
    assert_eq!(only_decision(&b.take()).step, 1);
}
