//! The control fallback and what it may trust: it repairs a violating chunk only when a fresh
//! result of the chunk's own digest judged it and found nothing but the violation, with a known
//! authorised instruction; it moves toward p̂ only when the distance alone triggered and the
//! attention is valid and good; its commands carry the judged chunk's digest.

use crate::router_support;

use ipc_schemas::*;
use router_support::*;
use vigil::router::RouterConfig;

fn no_repeat() -> RouterConfig {
    let mut c = RouterConfig::default();
    c.hierarchy.repeat_max = 0;
    c
}

/// A chunk from beside the camera mount into it: a violation the fallback could repair.
fn into_box(b: &mut Bench) -> Vec<[f32; DIM]> {
    b.tool = [0.65, 0.0, 0.45];
    rows([0.2, 0.0, 0.0], false, ROWS)
}

fn fallback_commands(ev: &[Event]) -> usize {
    commands(ev)
        .iter()
        .filter(|(h, _)| h.stage == u32::from(Stage::Fallback))
        .count()
}

/// The fallback held (escalated) and the stronger model was asked instead.
fn held_and_escalated(ev: &[Event]) {
    assert_eq!(fallback_commands(ev), 0, "{ev:#?}");
    let r = reruns(ev);
    assert_eq!(
        r.last().map(|r| r.common.source),
        Some(Source::Strong.into()),
        "{ev:#?}"
    );
}

#[test]
fn a_violation_judged_by_a_result_for_another_chunk_is_not_repaired() {
    let mut b = Bench::new(no_repeat());
    let raw = into_box(&mut b);
    b.first(&raw, Mon::WrongDigest);
    held_and_escalated(&b.take());
}

#[test]
fn a_violation_without_a_monitor_result_by_the_deadline_is_not_repaired() {
    let mut b = Bench::new(no_repeat());
    let raw = into_box(&mut b);
    let f = b.frame(0, 0, Source::Base, &raw);
    b.send(&f);
    b.advance(20 * MS);
    held_and_escalated(&b.take());
}

#[test]
fn a_violation_with_low_attention_is_not_repaired() {
    let mut b = Bench::new(no_repeat());
    let raw = into_box(&mut b);
    b.first(&raw, Mon::Attention);
    held_and_escalated(&b.take());
}

#[test]
fn a_violation_judged_good_by_its_own_fresh_result_is_repaired() {
    let mut b = Bench::new(no_repeat());
    let raw = into_box(&mut b);
    let f = b.first(&raw, Mon::Good);
    let ev = b.take();
    let (h, _) = &commands(&ev)[0];
    assert_eq!(
        (h.stage, h.chunk_digest, h.purified),
        (Stage::Fallback.into(), f.digest(), Purified::SUPPRESSED)
    );
}

#[test]
fn after_the_episode_ended_no_fallback_approves_under_an_unknown_instruction() {
    let mut b = Bench::new(no_repeat());
    let end = EpisodeHeader {
        common: Common::new(Source::None, 1, 0, 0),
        event: EpisodeEvent::End.into(),
        outcome: Outcome::Unknown.into(),
        judged_by: Judge::Operator.into(),
        ..Default::default()
    };
    // The control: the same chunk and result while the episode runs are repaired.
    let mut during = Bench::new(no_repeat());
    let raw = into_box(&mut during);
    during.first(&raw, Mon::Good);
    assert_eq!(fallback_commands(&during.take()), 1);

    b.feed(vigil::router::Input::Episode(&end));
    let raw = into_box(&mut b);
    b.first(&raw, Mon::Good);
    let ev = b.take();
    assert_eq!(fallback_commands(&ev), 0, "{ev:#?}");
    assert!(
        commands(&ev)
            .iter()
            .all(|(h, _)| h.stage == u32::from(Stage::Refuse)),
        "only a safe stop may be commanded: {ev:#?}"
    );
}

/// Three attempts whose result has only the distance triggered, as `edit` makes it.
fn distance_triggered(cfg: RouterConfig, edit: impl Fn(&mut MonitorHeader)) -> Vec<Event> {
    let mut b = Bench::new(cfg);
    let away = rows([0.0, 0.1, 0.0], false, ROWS);
    for attempt in 0..3 {
        let f = b.frame(0, attempt, Source::Base, &away);
        b.send(&f);
        let mut m = monitor(&f, Mon::Distance([0.6, 0.0, 0.3]));
        edit(&mut m);
        b.feed(vigil::router::Input::Monitor(&m));
    }
    b.take()
}

#[test]
fn the_move_toward_the_probe_target_needs_a_valid_attention_score() {
    let mut c = RouterConfig::default();
    c.monitors.require_attention = false;
    let ev = distance_triggered(c.clone(), |_| {});
    assert_eq!(fallback_commands(&ev), 1, "the control case moves");
    let ev = distance_triggered(c, |m| m.valid &= !Validity::ATTENTION);
    held_and_escalated(&ev);
}

#[test]
fn the_move_toward_the_probe_target_needs_a_good_lift() {
    let ev = distance_triggered(RouterConfig::default(), |m| m.lift = 0.8);
    held_and_escalated(&ev);
}

/// The rule: a command carries the digest of the model chunk it came from — unchanged
/// (`purified` 0), or changed as its `purified` bits say (speed scaled, suppressed, or replaced
/// by the fallback's move toward the p̂ that chunk's judgement gave) — and a safe-stop hold,
/// which comes from no chunk, carries 0. The decision carries the same digest.
#[test]
fn every_command_carries_the_digest_of_the_chunk_it_came_from() {
    let check = |ev: &[Event], digest: u64, purified: u32| {
        let (h, _) = &commands(ev)[0];
        assert_eq!((h.chunk_digest, h.purified), (digest, purified), "{h:?}");
        assert_eq!(only_decision(ev).chunk_digest, digest);
    };
    // Unchanged.
    let mut b = Bench::new(RouterConfig::default());
    let f = b.first(&rows([0.1, 0.0, 0.0], false, ROWS), Mon::Good);
    check(&b.take(), f.digest(), 0);
    // Slowed down.
    let mut b = Bench::new(RouterConfig::default());
    let f = b.first(&rows([0.4, 0.0, 0.0], false, ROWS), Mon::Good);
    check(&b.take(), f.digest(), Purified::SPEED_SCALED);
    // Repaired by the fallback.
    let mut b = Bench::new(no_repeat());
    let raw = into_box(&mut b);
    let f = b.first(&raw, Mon::Good);
    check(&b.take(), f.digest(), Purified::SUPPRESSED);
    // Replaced by the move toward p̂ of the last judged attempt.
    let mut b = Bench::new(RouterConfig::default());
    let away = rows([0.0, 0.1, 0.0], false, ROWS);
    let mut last = None;
    for attempt in 0..3 {
        last = Some(b.attempt(
            0,
            attempt,
            Source::Base,
            &away,
            Mon::Distance([0.6, 0.0, 0.3]),
        ));
    }
    let ev = b.take();
    assert_eq!(commands(&ev)[0].0.common.attempt, 2);
    check(&ev, last.expect("judged").digest(), Purified::SUPPRESSED);
    // A safe stop.
    let mut b = Bench::new(RouterConfig::default());
    b.first(&rows([0.1, 0.0, 0.0], false, ROWS), Mon::Alarm);
    let ev = b.take();
    let (h, _) = &commands(&ev)[0];
    assert_eq!((h.stage, h.chunk_digest), (Stage::Refuse.into(), 0));
}
