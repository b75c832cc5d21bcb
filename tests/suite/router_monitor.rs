//! What the router takes from the sidecar: the SAFE alarm from any result of the step (a
//! mismatched digest or thresholds version hides the scores, not the alarm), reason bits as
//! triggers, and the sidecar's death until a fresh result shows it alive again.

use crate::router_support;

use ipc_schemas::*;
use router_support::*;
use vigil::router::{AlertKind, Expectations, Input, LatchCause, RouterConfig};

fn moving() -> Vec<[f32; DIM]> {
    rows([0.1, 0.0, 0.0], false, ROWS)
}

fn alarm_latched(b: &Bench, ev: &[Event]) {
    assert_eq!(
        alerts(ev),
        [AlertKind::LatchedStop(LatchCause::SafeAlarm)],
        "{ev:#?}"
    );
    assert_eq!(b.router.latched(), Some(LatchCause::SafeAlarm));
    assert!(commands(ev)
        .iter()
        .all(|(h, _)| h.stage == u32::from(Stage::Refuse)));
}

#[test]
fn an_alarm_in_a_result_for_another_digest_still_stops_the_episode() {
    let mut b = Bench::new(RouterConfig::default());
    let f = b.frame(0, 0, Source::Base, &moving());
    b.send(&f);
    let mut m = monitor(&f, Mon::Alarm);
    m.chunk_digest ^= 1;
    b.feed(Input::Monitor(&m));
    let ev = b.take();
    assert!(reruns(&ev).is_empty());
    alarm_latched(&b, &ev);
}

#[test]
fn an_alarm_under_other_thresholds_still_stops_the_episode() {
    let expect = Expectations {
        thresholds_version: Some(7),
        ..Default::default()
    };
    let mut b = Bench::with(RouterConfig::default(), expect);
    b.first(&moving(), Mon::Alarm);
    let ev = b.take();
    alarm_latched(&b, &ev);
}

#[test]
fn a_late_alarm_for_an_earlier_attempt_stops_the_step_waiting_for_a_rerun() {
    let mut b = Bench::new(RouterConfig::default());
    let f = b.frame(0, 0, Source::Base, &moving());
    b.send(&f);
    b.advance(20 * MS);
    assert_eq!(reruns(&b.take()).len(), 1);
    b.judge(&f, Mon::Alarm);
    let ev = b.take();
    alarm_latched(&b, &ev);
    assert_eq!(only_decision(&ev).decision, Decision::Refuse);
}

#[test]
fn an_alarm_from_the_stronger_model_is_honoured_though_it_needs_no_monitors() {
    let mut c = RouterConfig::default();
    c.hierarchy.repeat_max = 0;
    let mut b = Bench::new(c);
    b.first(&moving(), Mon::Attention);
    b.take();
    let f = b.frame(0, 0, Source::Strong, &moving());
    b.judge(&f, Mon::Alarm);
    b.send(&f);
    let ev = b.take();
    alarm_latched(&b, &ev);
}

#[test]
fn reason_bits_without_trigger_bits_still_trigger() {
    for (bit, stops) in [
        (Reason::DISTANCE_HIGH, false),
        (Reason::ATTENTION_LOW, false),
        (Reason::SAFE_ALARM, true),
    ] {
        let mut b = Bench::new(RouterConfig::default());
        let f = b.frame(0, 0, Source::Base, &moving());
        b.send(&f);
        let mut m = monitor(&f, Mon::Good);
        m.reasons = bit;
        b.feed(Input::Monitor(&m));
        let ev = b.take();
        assert!(
            commands(&ev)
                .iter()
                .all(|(h, _)| h.stage == u32::from(Stage::Refuse)),
            "{bit:#x} approved: {ev:#?}"
        );
        if stops {
            alarm_latched(&b, &ev);
        } else {
            assert_eq!(reruns(&ev).len(), 1, "{bit:#x}");
        }
    }
}

fn die_and_rearm(b: &mut Bench) {
    b.feed(Input::SidecarDead);
    assert_eq!(b.router.latched(), Some(LatchCause::SidecarDead));
    b.operator(OperatorCommand::Rearm);
    assert_eq!(b.router.latched(), None);
    b.take();
}

#[test]
fn after_a_rearm_nothing_is_approved_until_the_sidecar_is_seen_alive() {
    let mut b = Bench::new(RouterConfig::default());
    die_and_rearm(&mut b);
    // The sidecar stays silent: every stage times out or holds, and the stronger model, which
    // needs no monitors, answers with a chunk that passes the policy.
    let f = b.frame(1, 0, Source::Base, &moving());
    b.send(&f);
    b.advance_reporting(20 * MS);
    b.advance_reporting(150 * MS);
    b.advance_reporting(150 * MS);
    let r = reruns(&b.take());
    assert_eq!(
        r.last().map(|r| r.common.source),
        Some(Source::Strong.into())
    );
    b.send(&b.frame(1, 0, Source::Strong, &moving()));
    let ev = b.take();
    assert!(
        commands(&ev)
            .iter()
            .all(|(h, _)| h.stage == u32::from(Stage::Refuse)),
        "approved while the sidecar may be dead: {ev:#?}"
    );
    assert_ne!(only_decision(&ev).reasons & Reason::SIDECAR_DEAD, 0);
}

#[test]
fn a_result_from_before_the_death_does_not_show_the_sidecar_alive() {
    let mut b = Bench::new(RouterConfig::default());
    let f = b.frame(1, 0, Source::Base, &moving());
    b.judge(&f, Mon::Good);
    b.clock.advance(MS);
    die_and_rearm(&mut b);
    b.clock.advance(MS);
    b.send(&f);
    let ev = b.take();
    assert!(commands(&ev).is_empty(), "{ev:#?}");
    // A chunk captured after the death, judged good, shows it alive: approved, and so are
    // the steps after it.
    b.advance_reporting(PERIOD_NS);
    b.attempt(2, 0, Source::Base, &moving(), Mon::Good);
    let d = decisions(&b.take());
    assert_eq!(
        d.iter().map(|d| (d.step, d.decision)).collect::<Vec<_>>(),
        [(1, Decision::Refuse), (2, Decision::Approve)]
    );
    assert!(!b.router.sidecar_dead());
    b.advance_reporting(PERIOD_NS);
    b.attempt(3, 0, Source::Base, &moving(), Mon::Good);
    assert_eq!(only_decision(&b.take()).decision, Decision::Approve);
}

#[test]
fn a_result_that_arrived_before_its_rerun_was_asked_for_does_not_count() {
    let mut b = Bench::new(RouterConfig::default());
    // A result for attempt 1, with the digest its chunk will have, before anyone asked (the
    // controller reports at the chunk's capture: its state is the latest at or before it).
    b.robot_state();
    let early = b.frame(0, 1, Source::Base, &moving());
    b.judge(&early, Mon::Good);
    b.clock.advance(MS);
    b.first(&moving(), Mon::Attention);
    assert_eq!(reruns(&b.take()).len(), 1);
    b.clock.advance(MS);
    b.send(&early);
    let ev = b.take();
    assert!(commands(&ev).is_empty(), "{ev:#?}");
    b.judge(&early, Mon::Good);
    assert_eq!(only_decision(&b.take()).decision, Decision::Repeat);
}

#[test]
fn a_result_that_arrived_before_its_observation_was_captured_does_not_count() {
    let mut b = Bench::new(RouterConfig::default());
    let mut f = b.frame(0, 0, Source::Base, &moving());
    f.header.common.t_capture_ns += 10 * MS;
    b.judge(&f, Mon::Good);
    b.advance_reporting(10 * MS);
    b.send(&f);
    let ev = b.take();
    assert!(commands(&ev).is_empty(), "{ev:#?}");
    b.judge(&f, Mon::Good);
    assert_eq!(only_decision(&b.take()).decision, Decision::Approve);
}
