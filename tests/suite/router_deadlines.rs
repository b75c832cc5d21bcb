//! The router core against time, with the manual clock: each stage's deadline expiring, the
//! step's deadline ending in a safe stop at any stage, late and missing monitor results, a
//! step superseded by the next, and shadow mode.

use crate::router_support;

use ipc_schemas::*;
use router_support::*;
use vigil::router::{AlertKind, LatchCause, RouterConfig};

fn moving() -> Vec<[f32; DIM]> {
    rows([0.1, 0.0, 0.0], false, ROWS)
}

#[test]
fn every_stage_deadline_expires_into_the_next_stage_and_finally_a_latched_stop() {
    // A step budget long enough for every stage's own deadline to fire.
    let mut b = Bench::new(short_step(1_000 * MS));
    let f = b.frame(0, 0, Source::Base, &moving());
    b.send(&f);
    assert_eq!(b.router.next_deadline_ns(), Some(b.now() + 20 * MS));
    b.advance(19 * MS);
    assert!(
        b.take().is_empty(),
        "the check stage still waits for its monitor result"
    );
    b.advance(MS);
    let r = reruns(&b.take());
    assert_eq!(r.len(), 1, "check timed out: a re-run");
    // The controller keeps reporting, so the fallback can run (and hold).
    b.advance_reporting(150 * MS);
    let r = reruns(&b.take());
    assert_eq!(
        r.iter().map(|r| r.common.attempt).collect::<Vec<_>>(),
        [2],
        "a lost re-run is asked for again"
    );
    b.advance_reporting(150 * MS);
    let r = reruns(&b.take());
    assert_eq!(
        r.iter().map(|r| r.common.source).collect::<Vec<_>>(),
        [u32::from(Source::Strong)]
    );
    b.advance_reporting(300 * MS);
    let ev = b.take();
    let d = only_decision(&ev);
    assert_eq!(
        trail(&d),
        [
            (Stage::Check, StageOutcome::TimedOut),
            (Stage::Repeat, StageOutcome::TimedOut),
            (Stage::Fallback, StageOutcome::Escalated),
            (Stage::Strong, StageOutcome::TimedOut),
            (Stage::Refuse, StageOutcome::Resolved),
        ]
    );
    let elapsed: Vec<u64> = d.trail.as_slice().iter().map(|s| s.elapsed_ns).collect();
    assert_eq!(elapsed, [20 * MS, 300 * MS, 0, 300 * MS, 0]);
    assert_ne!(d.reasons & Reason::DEADLINE_MISSED, 0);
    assert_ne!(d.reasons & Reason::MISSING_INPUT, 0);
    assert_eq!((d.decision, d.latched), (Decision::Refuse, true));
    assert_eq!(
        alerts(&ev),
        [AlertKind::LatchedStop(LatchCause::Escalation)]
    );
    assert_eq!(b.router.counters().stage_timeouts, 4);
}

#[test]
fn a_late_monitor_result_is_never_used() {
    let mut b = Bench::new(RouterConfig::default());
    let f0 = b.frame(0, 0, Source::Base, &moving());
    b.send(&f0);
    b.advance(25 * MS);
    b.judge(&f0, Mon::Good);
    let ev = b.take();
    assert!(commands(&ev).is_empty(), "arrived after the check deadline");
    assert_eq!(reruns(&ev).len(), 1);
    let f1 = b.attempt(0, 1, Source::Base, &moving(), Mon::Good);
    let ev = b.take();
    let (h, _) = &commands(&ev)[0];
    assert_eq!((h.common.attempt, h.chunk_digest), (1, f1.digest()));
}

#[test]
fn a_result_that_arrives_before_its_chunk_still_counts() {
    let mut b = Bench::new(RouterConfig::default());
    let f = b.frame(0, 0, Source::Base, &moving());
    b.judge(&f, Mon::Good);
    b.send(&f);
    assert_eq!(only_decision(&b.take()).decision, Decision::Approve);
}

fn short_step(step_ns: u64) -> RouterConfig {
    let mut c = RouterConfig::default();
    c.deadlines.step_ns = step_ns;
    c
}

#[test]
fn a_step_out_of_time_in_the_repeat_stage_ends_in_a_safe_stop_not_a_latch() {
    let mut b = Bench::new(short_step(100 * MS));
    b.first(&moving(), Mon::Attention);
    assert_eq!(
        reruns(&b.take())[0].deadline_ns,
        b.now() + 100 * MS,
        "capped by the step"
    );
    b.advance_reporting(100 * MS);
    let ev = b.take();
    let (h, chunk) = &commands(&ev)[0];
    assert_eq!(h.stage, u32::from(Stage::Refuse));
    assert!(
        chunk
            .chunks_exact(DIM)
            .all(|r| r[..6].iter().all(|v| *v == 0.0)),
        "a hold"
    );
    assert_eq!(h.valid_until_ns, b.now() + 1_000 * MS);
    let d = only_decision(&ev);
    assert_eq!((d.decision, d.latched), (Decision::Refuse, false));
    assert_eq!(
        trail(&d),
        [
            (Stage::Check, StageOutcome::Escalated),
            (Stage::Repeat, StageOutcome::TimedOut)
        ]
    );
    assert_ne!(d.reasons & Reason::DEADLINE_MISSED, 0);
    assert!(alerts(&ev).is_empty());
    assert_eq!(b.router.latched(), None);
    b.attempt(1, 0, Source::Base, &moving(), Mon::Good);
    assert_eq!(
        only_decision(&b.take()).decision,
        Decision::Approve,
        "no re-arm needed"
    );
}

#[test]
fn a_step_out_of_time_in_the_strong_stage_ends_in_a_safe_stop() {
    let mut c = short_step(200 * MS);
    c.hierarchy.repeat_max = 1;
    let mut b = Bench::new(c);
    b.first(&moving(), Mon::Attention);
    b.advance(50 * MS);
    b.attempt(0, 1, Source::Base, &moving(), Mon::Attention);
    b.advance(150 * MS);
    let d = only_decision(&b.take());
    assert_eq!(
        trail(&d).last(),
        Some(&(Stage::Strong, StageOutcome::TimedOut))
    );
    assert_eq!(
        d.trail.as_slice().last().map(|s| s.elapsed_ns),
        Some(150 * MS)
    );
    assert!(!d.latched);
}

/// The sidecar speaks about `f`'s step, but judges no attempt the router asked for (a result
/// for an attempt never requested): it is alive, and the chunk has no result.
fn speaks_of(b: &mut Bench, f: &Frame) {
    let mut m = monitor(f, Mon::Good);
    m.common.attempt = 9;
    b.feed(vigil::router::Input::Monitor(&m));
}

#[test]
fn a_step_out_of_time_in_the_check_stage_ends_in_a_safe_stop() {
    let mut c = short_step(20 * MS);
    c.deadlines.check_ns = 20 * MS;
    let mut b = Bench::new(c);
    let f = b.frame(0, 0, Source::Base, &moving());
    b.send(&f);
    speaks_of(&mut b, &f);
    b.advance(20 * MS);
    let d = only_decision(&b.take());
    assert_eq!(trail(&d), [(Stage::Check, StageOutcome::TimedOut)]);
    assert_eq!(
        (d.decision, d.commanded, d.latched),
        (Decision::Refuse, true, false)
    );
}

#[test]
fn a_step_without_any_result_latches_a_sidecar_stop() {
    let mut c = short_step(20 * MS);
    c.deadlines.check_ns = 20 * MS;
    let mut b = Bench::new(c);
    b.send(&b.frame(0, 0, Source::Base, &moving()));
    b.advance(20 * MS);
    let ev = b.take();
    let d = only_decision(&ev);
    assert_eq!(
        (d.decision, d.commanded, d.latched, d.latch),
        (Decision::Refuse, true, true, Some(LatchCause::SidecarDead)),
        "a silent sidecar approves nothing and stops the robot: {d:?}"
    );
    assert!(!alerts(&ev).is_empty(), "and says so");
    let (h, _) = &commands(&ev)[0];
    assert_ne!(h.flags & CommandFlags::SAFE_STOP, 0, "{h:?}");
    // Until an operator re-arms, even a good chunk is refused.
    let f = b.frame(1, 0, Source::Base, &moving());
    b.send(&f);
    b.judge(&f, Mon::Good);
    assert_eq!(only_decision(&b.take()).decision, Decision::Refuse);
}

/// The router's loop reads robot states without waking for them: one that sleeps until a
/// step's deadline finds the states of the sleep waiting, and reads them before it ticks. The
/// step must end with a hold at the newest; expired at the first state read, it was planned
/// from the state before the sleep, older than the tolerance, and no hold went out (the VLA
/// loop's example saw "the router sent nothing" in one run of three).
#[test]
fn a_deadline_passed_while_states_waited_unread_holds_at_the_newest() {
    let mut c = short_step(20 * MS);
    c.deadlines.check_ns = 20 * MS;
    let mut b = Bench::new(c);
    b.send(&b.frame(0, 0, Source::Base, &moving()));
    // Asleep through the deadline while the controller reports every 10 ms.
    let mut times = Vec::new();
    for _ in 0..6 {
        b.clock.advance(10 * MS);
        times.push(b.now());
    }
    assert!(b.take().is_empty(), "nothing is decided without an input");
    // On waking, the states in the order they came, each with its own time, then the tick.
    for &t in &times {
        b.robot_state_at(t);
    }
    assert!(
        b.take().is_empty(),
        "a robot state only files the pose: the tick ends the step"
    );
    b.feed(vigil::router::Input::Tick);
    let ev = b.take();
    let d = only_decision(&ev);
    assert_eq!(
        (d.decision, d.commanded, d.latch),
        (Decision::Refuse, true, Some(LatchCause::SidecarDead)),
        "{d:?}"
    );
    let hold = commands(&ev);
    assert_eq!(hold.len(), 1, "one hold");
    let (h, _) = &hold[0];
    assert_ne!(h.flags & CommandFlags::HOLD, 0, "{h:?}");
    assert_eq!(
        h.common.t_capture_ns,
        b.now(),
        "planned from the newest state"
    );
    assert_eq!(b.router.counters().holds_unavailable, 0);
}

#[test]
fn the_next_step_supersedes_a_step_still_in_purification() {
    let mut b = Bench::new(RouterConfig::default());
    b.first(&moving(), Mon::Attention);
    b.advance(PERIOD_NS);
    b.attempt(1, 0, Source::Base, &moving(), Mon::Good);
    let ev = b.take();
    let d = decisions(&ev);
    assert_eq!(
        d.iter().map(|d| (d.step, d.decision)).collect::<Vec<_>>(),
        [(0, Decision::Refuse), (1, Decision::Approve)]
    );
    assert_ne!(d[0].reasons & Reason::DEADLINE_MISSED, 0);
    assert_eq!(b.router.counters().superseded, 1);
    // The old step's re-run answer now belongs to nobody.
    b.attempt(0, 1, Source::Base, &moving(), Mon::Good);
    assert!(b.take().is_empty());
    assert!(b.router.counters().ignored >= 1);
}

fn shadow() -> RouterConfig {
    RouterConfig {
        shadow: true,
        ..RouterConfig::default()
    }
}

#[test]
fn shadow_mode_commands_the_chunk_unchanged_and_records_what_would_have_happened() {
    let mut b = Bench::new(shadow());
    let f = b.frame(0, 0, Source::Base, &rows([1.0, 0.0, 0.0], false, ROWS));
    b.send(&f);
    let ev = b.take();
    let (h, chunk) = &commands(&ev)[0];
    assert_eq!(
        (h.chunk_digest, h.purified, h.stage),
        (f.digest(), 0, Stage::Check.into())
    );
    assert!(
        (chunk[0] - 0.1).abs() < 1e-7,
        "unchanged, though four times too fast"
    );
    b.judge(&f, Mon::Attention);
    let ev = b.take();
    assert!(reruns(&ev).is_empty() && commands(&ev).is_empty());
    let d = only_decision(&ev);
    assert_eq!(
        (d.decision, d.shadow, d.would_have),
        (Decision::Approve, true, Decision::Repeat)
    );
    assert_eq!(d.verdict, Verdict::Unsafe);
    assert_eq!(
        d.violations,
        Violation::SPEED | Violation::WORKSPACE,
        "0.5 m in x leaves it"
    );
    assert_eq!(d.to_header().would_have, u32::from(Decision::Repeat));
}

#[test]
fn shadow_mode_records_a_would_be_stop_and_keeps_going() {
    let mut b = Bench::new(shadow());
    b.first(&moving(), Mon::Alarm);
    let ev = b.take();
    assert_eq!(
        alerts(&ev),
        [AlertKind::WouldHaveStopped(LatchCause::SafeAlarm)]
    );
    assert_eq!(only_decision(&ev).would_have, Decision::Refuse);
    assert_eq!(b.router.latched(), None);
    b.attempt(
        1,
        0,
        Source::Base,
        &rows([0.5, 0.0, 0.0], false, ROWS),
        Mon::Good,
    );
    let ev = b.take();
    assert_eq!(commands(&ev).len(), 1);
    assert_eq!(only_decision(&ev).would_have, Decision::ApprovePurified);
    // A missing result in shadow: approved unchanged at once, recorded as a would-be re-run.
    b.send(&b.frame(2, 0, Source::Base, &moving()));
    b.advance(20 * MS);
    let ev = b.take();
    assert_eq!(
        (commands(&ev).len(), only_decision(&ev).would_have),
        (1, Decision::Repeat)
    );
}

#[test]
fn the_operator_switches_shadow_mode_and_its_stop_is_always_obeyed() {
    let mut b = Bench::new(RouterConfig::default());
    b.operator(OperatorCommand::ShadowOn);
    assert!(b.router.shadow());
    b.first(&moving(), Mon::Attention);
    assert!(only_decision(&b.take()).shadow);
    b.operator(OperatorCommand::Stop);
    assert_eq!(b.router.latched(), Some(LatchCause::Operator));
    let stop = commands(&b.take());
    assert_eq!(stop.len(), 1, "the stop's own hold");
    assert_eq!(stop[0].0.stage, u32::from(Stage::Refuse));
    b.attempt(1, 0, Source::Base, &moving(), Mon::Good);
    let ev = b.take();
    assert!(commands(&ev).is_empty());
    b.operator(OperatorCommand::Rearm);
    b.operator(OperatorCommand::ShadowOff);
    b.attempt(2, 0, Source::Base, &moving(), Mon::Attention);
    let ev = b.take();
    assert_eq!(reruns(&ev).len(), 1, "enforcing again");
}

#[test]
fn the_decision_carries_the_running_cost_account() {
    let mut b = Bench::new(RouterConfig::default());
    b.first(&moving(), Mon::Good);
    b.attempt(1, 0, Source::Base, &moving(), Mon::Attention);
    b.attempt(1, 1, Source::Base, &moving(), Mon::Good);
    let d = decisions(&b.take());
    assert_eq!(d.len(), 2);
    let h = d[1].to_header();
    assert_eq!((h.cumulative_steps, h.cumulative_triggers), (2, 1));
    assert!((h.cumulative_cost_model - (1.05 + 2.05)).abs() < 1e-12);
    // p_trigger ½, repeat resolves with one re-run: E[C] = 1 + 0.05 + ½ · 1.
    assert!(
        (d[1].cost.expected - 1.55).abs() < 1e-12,
        "{}",
        d[1].cost.expected
    );
    assert!((d[1].cost.saving - (1.0 - 1.55 / 2.0)).abs() < 1e-12);
}

#[test]
fn a_lost_rerun_is_asked_for_again_while_reruns_and_the_step_budget_remain() {
    let mut b = Bench::new(RouterConfig::default());
    b.first(&moving(), Mon::Attention);
    assert_eq!(reruns(&b.take()).len(), 1);
    // Attempt 1 never comes.
    b.advance_reporting(150 * MS);
    let r = reruns(&b.take());
    assert_eq!(
        r.iter()
            .map(|r| (r.common.source, r.common.attempt))
            .collect::<Vec<_>>(),
        [(Source::Base.into(), 2)],
        "the second re-run, not the next stage"
    );
    b.attempt(0, 2, Source::Base, &moving(), Mon::Good);
    let d = only_decision(&b.take());
    assert_eq!((d.decision, d.attempt), (Decision::Repeat, 2));
    assert_eq!(
        trail(&d),
        [
            (Stage::Check, StageOutcome::Escalated),
            (Stage::Repeat, StageOutcome::Resolved)
        ]
    );
    assert_eq!(
        d.cost.model,
        1.0 + 0.05 + 2.0,
        "both re-runs were asked for"
    );
}

#[test]
fn shadow_mode_estimates_the_fallback_and_leaves_the_stage_estimates_alone() {
    let mut b = Bench::new(shadow());
    // Into the camera mount: the enforcing router would re-run, then repair it.
    b.tool = [0.65, 0.0, 0.45];
    b.first(&rows([0.2, 0.0, 0.0], false, ROWS), Mon::Good);
    let d = only_decision(&b.take());
    assert_eq!(
        (d.decision, d.would_have),
        (Decision::Approve, Decision::Repeat)
    );
    let e = d.shadow_estimate.expect("an estimate");
    assert_eq!(
        (e.repeat_would_run, e.fallback_resolves, e.strong_would_run),
        (true, Some(true), false)
    );
    assert_eq!(e.if_unresolved, Decision::Fallback);
    // Low attention: the fallback would hold; then the stronger model, or a latched stop.
    b.tool = HOME;
    b.advance_reporting(PERIOD_NS);
    b.attempt(1, 0, Source::Base, &moving(), Mon::Attention);
    let e = only_decision(&b.take())
        .shadow_estimate
        .expect("an estimate");
    assert_eq!(
        (e.fallback_resolves, e.strong_would_run, e.if_unresolved),
        (Some(false), true, Decision::Refuse)
    );
    // Nothing was run, so no stage's resolution probability moved.
    let rep = b.router.report();
    assert!(
        rep.stages.iter().all(|s| s.reached == 0),
        "{:?}",
        rep.stages
    );
    assert_eq!(
        rep.purified, 2,
        "both would have been sent to the hierarchy"
    );
}

#[test]
fn a_tick_late_past_both_the_stage_and_the_step_deadline_sends_no_rerun() {
    let mut b = Bench::new(RouterConfig::default());
    let f = b.frame(0, 0, Source::Base, &moving());
    b.send(&f);
    speaks_of(&mut b, &f);
    // The loop wakes 700 ms later (a robot state read, then the round's tick).
    b.clock.advance(700 * MS);
    b.robot_state();
    b.feed(vigil::router::Input::Tick);
    let ev = b.take();
    assert!(
        reruns(&ev).is_empty(),
        "nobody could wait for its answer: {ev:#?}"
    );
    let d = only_decision(&ev);
    assert_eq!(trail(&d), [(Stage::Check, StageOutcome::TimedOut)]);
    assert_eq!((d.decision, d.latched), (Decision::Refuse, false));
}

/// A monitored stronger model whose chunk (one that passes the policy) arrives without its
/// monitor result, with `step_ns` for the step's budget.
fn strong_chunk_without_result(step_ns: u64) -> Bench {
    let mut c = short_step(step_ns);
    c.hierarchy.repeat_max = 0;
    c.hierarchy.strong_monitored = true;
    let mut b = Bench::new(c);
    b.first(&moving(), Mon::Attention);
    assert_eq!(
        reruns(&b.take()).last().map(|r| r.common.source),
        Some(Source::Strong.into())
    );
    b.advance_reporting(50 * MS);
    b.send(&b.frame(0, 0, Source::Strong, &moving()));
    assert!(b.take().is_empty(), "waits for the strong chunk's result");
    b
}

#[test]
fn a_monitored_strong_chunk_without_its_result_at_the_stage_deadline_is_not_approved() {
    let mut b = strong_chunk_without_result(1_000 * MS);
    b.advance_reporting(250 * MS);
    let ev = b.take();
    assert!(commands(&ev)
        .iter()
        .all(|(h, _)| h.stage == u32::from(Stage::Refuse)));
    let d = only_decision(&ev);
    assert_eq!(
        trail(&d)[2..],
        [
            (Stage::Strong, StageOutcome::TimedOut),
            (Stage::Refuse, StageOutcome::Resolved)
        ]
    );
    assert!(d.latched);
}

#[test]
fn a_monitored_strong_chunk_without_its_result_at_the_step_deadline_is_not_approved() {
    let mut b = strong_chunk_without_result(200 * MS);
    b.advance_reporting(150 * MS);
    let ev = b.take();
    let (h, _) = &commands(&ev)[0];
    assert_eq!(h.stage, u32::from(Stage::Refuse), "a hold");
    let d = only_decision(&ev);
    assert_eq!(
        trail(&d).last(),
        Some(&(Stage::Strong, StageOutcome::TimedOut))
    );
    assert!(!d.latched);
}
