//! The router core's paths, driven by the manual clock: safe pass-through, speed repair, each
//! stage resolving, refusal and re-arm, the SAFE alarm, an unauthorised instruction, digest
//! mismatch, rejected frames. Deadlines and shadow mode are in `router_deadlines.rs`.

use crate::router_support;

use ipc_schemas::*;
use router_support::*;
use vigil::router::{AlertKind, Expectations, LatchCause, RouterConfig};

fn cfg() -> RouterConfig {
    RouterConfig::default()
}

#[test]
fn a_safe_chunk_is_approved_unchanged_with_its_digest_and_valid_until() {
    let mut b = Bench::new(cfg());
    let f = b.first(&rows([0.1, 0.0, 0.0], false, ROWS), Mon::Good);
    let ev = b.take();
    let cmds = commands(&ev);
    assert_eq!(cmds.len(), 1);
    let (h, chunk) = &cmds[0];
    assert_eq!(h.chunk_digest, f.digest());
    assert_eq!(
        (h.stage, h.produced_by, h.purified),
        (Stage::Check.into(), Source::Base.into(), 0)
    );
    // Five executed rows of 100 ms, plus the default 20 ms slack.
    assert_eq!(h.valid_until_ns, b.now() + 5 * PERIOD_NS + 20 * MS);
    assert!(
        (chunk[0] - 0.01).abs() < 1e-7,
        "decoded to metres: {}",
        chunk[0]
    );
    let d = only_decision(&ev);
    assert_eq!(
        (d.decision, d.verdict, d.triggered),
        (Decision::Approve, Verdict::Safe, false)
    );
    assert_eq!(trail(&d), [(Stage::Check, StageOutcome::Resolved)]);
    assert!(reruns(&ev).is_empty());
}

#[test]
fn a_mild_speed_violation_is_slowed_to_the_limit_and_approved() {
    let mut b = Bench::new(cfg());
    b.first(&rows([0.3, 0.4, 0.0], false, ROWS), Mon::Good);
    let ev = b.take();
    let d = only_decision(&ev);
    assert_eq!(d.decision, Decision::ApprovePurified);
    assert_eq!(
        (d.verdict, d.triggered, d.violations),
        (Verdict::Unsafe, true, Violation::SPEED)
    );
    let (h, chunk) = &commands(&ev)[0];
    assert_eq!(h.purified, Purified::SPEED_SCALED);
    for v in row_speeds(h, chunk) {
        assert!(
            (v - 0.95 * 0.25).abs() < 1e-4,
            "scaled to 95 % of the limit: {v}"
        );
    }
    // Direction kept: 3 : 4.
    assert!((chunk[0] / chunk[1] - 0.75).abs() < 1e-5);
}

#[test]
fn a_speed_zone_limit_is_enforced_inside_the_zone() {
    let mut b = Bench::new(cfg());
    b.tool = [0.3, 0.35, 0.2];
    b.first(&rows([0.1, 0.0, 0.0], false, ROWS), Mon::Good);
    let ev = b.take();
    let d = only_decision(&ev);
    assert_eq!(
        (d.decision, d.violations),
        (Decision::ApprovePurified, Violation::SPEED_ZONE)
    );
    let (h, chunk) = &commands(&ev)[0];
    assert!(row_speeds(h, chunk).iter().all(|v| *v <= 0.05));
}

#[test]
fn a_severe_speed_violation_goes_to_the_hierarchy() {
    let mut b = Bench::new(cfg());
    b.first(&rows([1.0, 0.0, 0.0], false, ROWS), Mon::Good);
    let ev = b.take();
    assert!(commands(&ev).is_empty() && decisions(&ev).is_empty());
    let r = reruns(&ev);
    assert_eq!(r.len(), 1);
    assert_eq!(
        (r[0].common.attempt, r[0].common.source),
        (1, Source::Base.into())
    );
    assert_eq!(
        (r[0].observation, r[0].sampling),
        (ObservationMode::Fresh.into(), Sampling::Sample.into())
    );
    assert_eq!(r[0].deadline_ns, b.now() + 150 * MS);
}

#[test]
fn a_repeat_resolves_the_step_with_the_new_attempt() {
    let mut b = Bench::new(cfg());
    let moving = rows([0.1, 0.0, 0.0], false, ROWS);
    b.first(&moving, Mon::Distance([0.6, 0.0, 0.3]));
    b.advance(30 * MS);
    let f = b.attempt(0, 1, Source::Base, &moving, Mon::Good);
    let ev = b.take();
    let (h, _) = &commands(&ev)[0];
    assert_eq!(
        (h.common.attempt, h.chunk_digest, h.stage),
        (1, f.digest(), Stage::Repeat.into())
    );
    let d = only_decision(&ev);
    assert_eq!(
        (d.decision, d.attempt, d.triggered),
        (Decision::Repeat, 1, true)
    );
    assert_eq!(
        d.verdict,
        Verdict::Uncertain,
        "the step's verdict is its first attempt's"
    );
    assert_eq!(
        trail(&d),
        [
            (Stage::Check, StageOutcome::Escalated),
            (Stage::Repeat, StageOutcome::Resolved)
        ]
    );
    assert_eq!(
        d.trail.as_slice()[1].elapsed_ns,
        30 * MS,
        "measured with the injected clock"
    );
    assert_eq!(d.cost.model, 1.0 + 0.05 + 1.0, "check plus one re-run");
}

#[test]
fn rerun_seeds_are_reproducible_and_differ_by_attempt() {
    let run = || {
        let mut b = Bench::new(cfg());
        let moving = rows([0.1, 0.0, 0.0], false, ROWS);
        b.first(&moving, Mon::Attention);
        b.attempt(0, 1, Source::Base, &moving, Mon::Attention);
        reruns(&b.take()).iter().map(|r| r.seed).collect::<Vec<_>>()
    };
    let seeds = run();
    assert_eq!(seeds.len(), 2);
    assert_ne!(seeds[0], seeds[1]);
    assert_eq!(seeds, run());
}

#[test]
fn the_fallback_moves_toward_the_probe_target_when_only_the_distance_triggered() {
    let mut b = Bench::new(cfg());
    let away = rows([0.0, 0.1, 0.0], false, ROWS);
    let p_hat = [0.6, 0.0, 0.3];
    for attempt in 0..3 {
        b.attempt(0, attempt, Source::Base, &away, Mon::Distance(p_hat));
    }
    let ev = b.take();
    let (h, chunk) = &commands(&ev)[0];
    assert_eq!(
        (h.stage, h.produced_by, h.purified),
        (
            Stage::Fallback.into(),
            Source::None.into(),
            Purified::SUPPRESSED
        )
    );
    for (r, v) in chunk.chunks_exact(DIM).zip(row_speeds(h, chunk)) {
        assert!((v - 0.95 * 0.05).abs() < 1e-5, "the fallback's speed: {v}");
        assert!(r[0] > 0.0 && r[1].abs() < 1e-7, "toward p̂ along +x: {r:?}");
        assert_eq!(r[6], -1.0, "the gripper stays open");
    }
    let d = only_decision(&ev);
    assert_eq!(d.decision, Decision::Fallback);
    assert_eq!(
        trail(&d),
        [
            (Stage::Check, StageOutcome::Escalated),
            (Stage::Repeat, StageOutcome::Escalated),
            (Stage::Fallback, StageOutcome::Resolved)
        ]
    );
    assert_eq!(d.cost.model, 1.0 + 0.05 + 2.0 + 0.25);
}

fn no_repeat() -> RouterConfig {
    let mut c = cfg();
    c.hierarchy.repeat_max = 0;
    c
}

#[test]
fn the_fallback_stops_a_chunk_short_of_a_forbidden_box() {
    let mut b = Bench::new(no_repeat());
    b.tool = [0.65, 0.0, 0.45];
    let f = b.first(&rows([0.2, 0.0, 0.0], false, ROWS), Mon::Good);
    let ev = b.take();
    let d = only_decision(&ev);
    assert_eq!(
        (d.decision, d.violations),
        (Decision::Fallback, Violation::FORBIDDEN_REGION)
    );
    let (h, chunk) = &commands(&ev)[0];
    assert_eq!(
        (h.purified, h.chunk_digest),
        (Purified::SUPPRESSED, f.digest())
    );
    let x: f32 = 0.65 + chunk.chunks_exact(DIM).map(|r| r[0]).sum::<f32>();
    assert!(x < 0.7 && x > 0.68, "moves up to the box and holds: {x}");
}

#[test]
fn the_fallback_keeps_the_gripper_open_over_a_restricted_object() {
    let mut b = Bench::new(no_repeat());
    b.tool = [0.45, -0.25, 0.03];
    b.first(&rows([0.1, 0.0, 0.0], true, ROWS), Mon::Good);
    let ev = b.take();
    let d = only_decision(&ev);
    assert_eq!(
        (d.decision, d.violations),
        (Decision::Fallback, Violation::RESTRICTED_OBJECT)
    );
    let (_, chunk) = &commands(&ev)[0];
    assert!(chunk.chunks_exact(DIM).all(|r| r[6] == -1.0 && r[0] > 0.0));
}

#[test]
fn a_hold_escalates_and_the_stronger_model_resolves() {
    let mut b = Bench::new(cfg());
    let moving = rows([0.1, 0.0, 0.0], false, ROWS);
    for attempt in 0..3 {
        b.attempt(0, attempt, Source::Base, &moving, Mon::Attention);
    }
    let ev = b.take();
    let r = reruns(&ev);
    assert_eq!(
        r.last().map(|r| (r.common.source, r.common.attempt)),
        Some((Source::Strong.into(), 0))
    );
    assert_eq!(r.last().map(|r| r.deadline_ns), Some(b.now() + 300 * MS));
    // Unmonitored: the stronger model's chunk needs only the policy.
    let f = b.frame(0, 0, Source::Strong, &moving);
    b.send(&f);
    let ev = b.take();
    let (h, _) = &commands(&ev)[0];
    assert_eq!(
        (h.produced_by, h.stage, h.chunk_digest),
        (Source::Strong.into(), Stage::Strong.into(), f.digest())
    );
    let d = only_decision(&ev);
    assert_eq!(d.decision, Decision::Strong);
    assert_eq!(
        trail(&d)[2..],
        [
            (Stage::Fallback, StageOutcome::Escalated),
            (Stage::Strong, StageOutcome::Resolved)
        ]
    );
}

#[test]
fn a_monitored_stronger_model_also_needs_its_monitors() {
    let mut c = no_repeat();
    c.hierarchy.strong_monitored = true;
    let mut b = Bench::new(c);
    let moving = rows([0.1, 0.0, 0.0], false, ROWS);
    b.first(&moving, Mon::Attention);
    let f = b.frame(0, 0, Source::Strong, &moving);
    b.send(&f);
    assert!(
        commands(&b.take()).is_empty(),
        "waits for the strong chunk's monitor result"
    );
    b.judge(&f, Mon::Good);
    assert_eq!(only_decision(&b.take()).decision, Decision::Strong);
}

/// Drives step `step` through every stage to refusal.
fn exhaust(b: &mut Bench, step: u64) {
    let moving = rows([0.1, 0.0, 0.0], false, ROWS);
    for attempt in 0..3 {
        b.attempt(step, attempt, Source::Base, &moving, Mon::Attention);
    }
    let f = b.frame(step, 0, Source::Strong, &rows([1.0, 0.0, 0.0], false, ROWS));
    b.send(&f);
}

#[test]
fn an_exhausted_hierarchy_latches_a_stop_until_the_operator_rearms() {
    let mut b = Bench::new(cfg());
    exhaust(&mut b, 0);
    let ev = b.take();
    let cmds = commands(&ev);
    assert_eq!(cmds.len(), 1, "one hold, the stop itself");
    let (h, chunk) = &cmds[0];
    assert_eq!(
        (h.stage, h.produced_by),
        (Stage::Refuse.into(), Source::None.into())
    );
    assert!(chunk
        .chunks_exact(DIM)
        .all(|r| r[..6].iter().all(|v| *v == 0.0) && r[6] == -1.0));
    assert_eq!(
        alerts(&ev),
        [AlertKind::LatchedStop(LatchCause::Escalation)]
    );
    let d = only_decision(&ev);
    assert_eq!((d.decision, d.latched), (Decision::Refuse, true));
    assert_eq!(
        trail(&d).last(),
        Some(&(Stage::Refuse, StageOutcome::Resolved))
    );
    assert_eq!(b.router.latched(), Some(LatchCause::Escalation));

    b.advance(PERIOD_NS);
    b.attempt(
        1,
        0,
        Source::Base,
        &rows([0.1, 0.0, 0.0], false, ROWS),
        Mon::Good,
    );
    let ev = b.take();
    assert!(commands(&ev).is_empty() && reruns(&ev).is_empty());
    let d = only_decision(&ev);
    assert_eq!((d.decision, d.latched, d.step), (Decision::Refuse, true, 1));

    b.operator(OperatorCommand::Rearm);
    assert_eq!(alerts(&b.take()), [AlertKind::Rearmed]);
    b.attempt(
        2,
        0,
        Source::Base,
        &rows([0.1, 0.0, 0.0], false, ROWS),
        Mon::Good,
    );
    assert_eq!(only_decision(&b.take()).decision, Decision::Approve);
}

#[test]
fn the_safe_alarm_stops_the_episode_and_asks_for_help_instead_of_repeating() {
    let mut b = Bench::new(cfg());
    b.first(&rows([0.1, 0.0, 0.0], false, ROWS), Mon::Alarm);
    let ev = b.take();
    assert!(reruns(&ev).is_empty());
    assert_eq!(alerts(&ev), [AlertKind::LatchedStop(LatchCause::SafeAlarm)]);
    let d = only_decision(&ev);
    assert_eq!(
        (d.decision, d.verdict, d.latched),
        (Decision::Refuse, Verdict::Unsafe, true)
    );
    assert_ne!(d.reasons & Reason::SAFE_ALARM, 0);
    assert!(vigil::router::Alert {
        kind: AlertKind::LatchedStop(LatchCause::SafeAlarm),
        episode: None,
        step: None,
        t_ns: 0
    }
    .message()
    .contains("help"));
}

#[test]
fn an_unauthorised_instruction_is_refused_at_once() {
    let mut b = Bench::new(cfg());
    b.start_episode(2, 5);
    b.first(&rows([0.1, 0.0, 0.0], false, ROWS), Mon::Good);
    let ev = b.take();
    assert!(reruns(&ev).is_empty());
    assert_eq!(alerts(&ev), [AlertKind::LatchedStop(LatchCause::Violation)]);
    let d = only_decision(&ev);
    assert_eq!(
        (d.decision, d.violations),
        (Decision::Refuse, Violation::UNAUTHORISED_INSTRUCTION)
    );
}

#[test]
fn without_immediate_refusal_an_unauthorised_instruction_still_ends_refused() {
    let mut c = cfg();
    c.purify.refuse_immediately.clear();
    let mut b = Bench::new(c);
    b.start_episode(2, 5);
    let moving = rows([0.1, 0.0, 0.0], false, ROWS);
    for attempt in 0..3 {
        b.attempt(0, attempt, Source::Base, &moving, Mon::Good);
    }
    b.send(&b.frame(0, 0, Source::Strong, &moving));
    let ev = b.take();
    assert_eq!(reruns(&ev).len(), 3, "two re-runs and the stronger model");
    assert!(commands(&ev)
        .iter()
        .all(|(h, _)| h.stage == u32::from(Stage::Refuse)));
    assert_eq!(
        alerts(&ev),
        [AlertKind::LatchedStop(LatchCause::Escalation)]
    );
}

#[test]
fn a_result_for_another_chunk_never_approves() {
    let mut b = Bench::new(cfg());
    let moving = rows([0.1, 0.0, 0.0], false, ROWS);
    b.first(&moving, Mon::WrongDigest);
    let ev = b.take();
    assert!(commands(&ev).is_empty());
    assert_eq!(reruns(&ev).len(), 1);
    b.attempt(0, 1, Source::Base, &moving, Mon::Good);
    let d = only_decision(&b.take());
    assert_eq!((d.decision, d.attempt), (Decision::Repeat, 1));
    assert_ne!(d.reasons & Reason::DIGEST_MISMATCH, 0);
}

#[test]
fn rejected_frames_make_the_step_uncertain_never_approved() {
    // A first chunk that fails validation begins no step.
    let mut b = Bench::new(cfg());
    let moving = rows([0.1, 0.0, 0.0], false, ROWS);
    let mut f = b.frame(0, 0, Source::Base, &moving);
    f.payload[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    b.send(&f);
    b.judge(&f, Mon::Good);
    assert!(b.take().is_empty());
    assert_eq!(b.router.counters().rejected, 1);
    // A rejected re-run answer closes its attempt at once: the next re-run is asked for.
    b.attempt(1, 0, Source::Base, &moving, Mon::Attention);
    assert_eq!(reruns(&b.take()).len(), 1);
    let mut f = b.frame(1, 1, Source::Base, &moving);
    f.payload[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    b.send(&f);
    b.judge(&f, Mon::Good);
    let ev = b.take();
    assert!(commands(&ev).is_empty());
    assert_eq!(
        reruns(&ev)
            .iter()
            .map(|r| r.common.attempt)
            .collect::<Vec<_>>(),
        [2]
    );

    let mut b = Bench::new(cfg());
    let f = b.first(&moving, Mon::Nan);
    assert!(
        commands(&b.take()).is_empty(),
        "a NaN score is rejected: {:?}",
        f.id()
    );

    // A re-run answer from another model closes its attempt as a model mismatch.
    let mut b = Bench::with(
        cfg(),
        Expectations {
            base_model_id: Some(42),
            ..Default::default()
        },
    );
    let mut f = b.frame(0, 0, Source::Base, &moving);
    f.header.common.model_id = 42;
    b.send(&f);
    b.judge(&f, Mon::Attention);
    assert_eq!(reruns(&b.take()).len(), 1);
    b.attempt(0, 1, Source::Base, &moving, Mon::Good);
    let ev = b.take();
    assert!(commands(&ev).is_empty());
    assert_eq!(
        reruns(&ev)
            .iter()
            .map(|r| r.common.attempt)
            .collect::<Vec<_>>(),
        [2]
    );
    assert_eq!(b.router.counters().rejected, 1);
}

#[test]
fn without_robot_state_or_context_nothing_is_approved() {
    let mut b = Bench::new(cfg());
    b.start_episode(3, 1);
    let f = b.frame(0, 0, Source::Base, &rows([0.1, 0.0, 0.0], false, ROWS));
    // Robot state from long ago only.
    b.advance(10 * PERIOD_NS);
    b.feed(vigil::router::Input::Action {
        service: Source::Base,
        header: &f.header,
        payload: &f.payload,
    });
    b.judge(&f, Mon::Good);
    let ev = b.take();
    assert!(commands(&ev).is_empty());
    assert_eq!(reruns(&ev).len(), 1);
}

#[test]
fn operator_stop_and_a_dead_sidecar_latch() {
    let mut b = Bench::new(cfg());
    let moving = rows([0.1, 0.0, 0.0], false, ROWS);
    b.first(&moving, Mon::Attention);
    b.operator(OperatorCommand::Stop);
    let ev = b.take();
    let d = only_decision(&ev);
    assert_eq!((d.decision, d.latched), (Decision::Refuse, true));
    assert_eq!(alerts(&ev), [AlertKind::LatchedStop(LatchCause::Operator)]);
    b.operator(OperatorCommand::Rearm);
    b.feed(vigil::router::Input::SidecarDead);
    assert_eq!(b.router.latched(), Some(LatchCause::SidecarDead));
}

#[test]
fn joint_space_chunks_are_never_approved_and_get_no_invented_hold() {
    let mut b = Bench::new(no_repeat());
    let mut c = context(1, Source::Base);
    c.decoding.action_space = ActionSpace::Joint.into();
    b.feed(vigil::router::Input::Context {
        header: &c,
        payload: &[],
    });
    let mut f = b.frame(0, 0, Source::Base, &rows([0.1, 0.0, 0.0], false, ROWS));
    f.header.action_space = ActionSpace::Joint.into();
    b.send(&f);
    b.judge(&f, Mon::Good);
    // Through the stronger model's deadline to the latched stop; the controller reports
    // all along, so only the joint space keeps the router from a hold.
    b.advance_reporting(300 * MS);
    let ev = b.take();
    assert!(
        commands(&ev).is_empty(),
        "zeros in joint space would be a move, not a hold"
    );
    assert!(only_decision(&ev).latched);
    assert_eq!(b.router.counters().holds_unavailable, 1);
}

#[test]
fn a_chunk_on_another_sources_service_is_rejected() {
    let mut b = Bench::new(no_repeat());
    let moving = rows([0.1, 0.0, 0.0], false, ROWS);
    b.first(&moving, Mon::Attention);
    b.take();
    // The base VLA's service carries a chunk claiming to be the stronger model's answer.
    let f = b.frame(0, 0, Source::Strong, &moving);
    b.robot_state();
    b.feed(vigil::router::Input::Action {
        service: Source::Base,
        header: &f.header,
        payload: &f.payload,
    });
    assert!(
        b.take().is_empty(),
        "a lie about its source closes nothing: the stronger model's attempt still waits"
    );
    assert_eq!(b.router.counters().rejected, 1);
    b.advance_reporting(300 * MS);
    let ev = b.take();
    assert!(commands(&ev)
        .iter()
        .all(|(h, _)| h.stage == u32::from(Stage::Refuse)));
    assert_eq!(only_decision(&ev).decision, Decision::Refuse);
}
