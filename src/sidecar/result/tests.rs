use ipc_schemas::{MonitorHeader, Phase, Reason, Verdict};
use proptest::prelude::*;

use super::*;
use crate::router::check::CheckReport;
use crate::router::config::MonitorRules;
use crate::router::verdict::{judge, Evidence};

const TH: Thresholds = Thresholds {
    version: 7,
    probe_approach_m: 0.1,
    probe_close_m: 0.05,
    min_lift: 2.0,
    safe_alarm: 0.8,
    lift_window: 1,
    safe_band: Vec::new(),
};

fn clean() -> Partial {
    Partial {
        digest: Some(42),
        p_hat: Some([0.4, 0.0, 0.1]),
        distance: Some((Phase::Approach, 0.02)),
        attention: Some(AttentionScores {
            c_t: 0.5,
            lift: 9.0,
            entropy: 2.0,
            peak: (0, 3, 4),
            vision_share: Some(0.6),
        }),
        lift_median: Some(9.0),
        safe: Some((0.1, false)),
        ..Partial::default()
    }
}

const DONE: Ending = Ending {
    missing: 0,
    deadline: false,
};

fn result(p: &Partial, end: Ending) -> MonitorHeader {
    let mut m = MonitorHeader::default();
    finish(p, end, &TH, &mut m);
    m
}

fn verdict(m: &MonitorHeader) -> Verdict {
    let e = Evidence {
        monitor: Some(m),
        monitored: true,
        reasons: 0,
        check: Some(&CheckReport::CLEAN),
    };
    judge(&e, &MonitorRules::default()).verdict
}

#[test]
fn a_clean_attempt_is_safe_and_each_fault_names_its_reason() {
    let m = result(&clean(), DONE);
    assert_eq!(
        (m.reasons, m.triggers, m.chunk_digest, m.thresholds_version),
        (0, 0, 42, 7)
    );
    assert_eq!(
        m.valid,
        Validity::DISTANCE | Validity::ATTENTION | Validity::SAFE | Validity::VISION_SHARE
    );
    assert_eq!(verdict(&m), Verdict::Safe);
    let far = Partial {
        distance: Some((Phase::Grasp, 0.07)),
        ..clean()
    };
    let m = result(&far, DONE);
    assert_eq!(
        (m.reasons, m.triggers, m.phase),
        (
            Reason::DISTANCE_HIGH,
            Trigger::DISTANCE,
            Phase::Grasp as u32
        )
    );
    let away = Partial {
        distance: Some((Phase::Approach, f32::INFINITY)),
        ..clean()
    };
    assert_eq!(
        result(&away, DONE).reasons,
        Reason::DISTANCE_HIGH | Reason::MOVING_AWAY
    );
    let late = result(
        &Partial {
            attention: None,
            ..clean()
        },
        Ending {
            missing: 0b100,
            deadline: true,
        },
    );
    assert_eq!(
        late.reasons,
        Reason::MISSING_INPUT | Reason::DEADLINE_MISSED
    );
    assert_eq!(late.valid & Validity::ATTENTION, 0);
    assert!(late.lift.is_nan());
    assert_eq!(verdict(&late), Verdict::Uncertain);
    let alarm = result(
        &Partial {
            safe: Some((0.9, false)),
            ..clean()
        },
        DONE,
    );
    assert_eq!((alarm.safe_alarm, alarm.reasons), (1, Reason::SAFE_ALARM));
    assert_eq!(verdict(&alarm), Verdict::Unsafe);
    let latched = result(
        &Partial {
            safe: Some((0.2, true)),
            ..clean()
        },
        DONE,
    );
    assert_eq!(latched.safe_alarm, 1);
}

/// Values around `typical` (both sides of its threshold), and the ones no number should be
/// mistaken for.
fn score(typical: f32) -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => 0.0f32..typical,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(-1.0f32),
    ]
}

fn partial() -> impl Strategy<Value = (Partial, Ending)> {
    (
        prop::option::of((
            prop::sample::select(vec![Phase::Approach, Phase::Grasp, Phase::Transport]),
            score(0.2),
        )),
        prop::option::of((score(1.0), score(4.0), prop::option::of(score(1.0)))),
        prop::option::of((score(1.0), prop::bool::ANY)),
        prop::sample::select(vec![
            0,
            Reason::FEATURES_FALLBACK,
            Reason::REJECTED_INPUT,
            Reason::MODEL_MISMATCH,
            Reason::TARGET_NOT_VISIBLE,
        ]),
        0u32..4,
        prop::bool::ANY,
        (prop::bool::ANY, score(3.0)),
    )
        .prop_map(
            |(d, a, s, reasons, missing, deadline, (has_p_hat, entropy))| {
                let p = Partial {
                    digest: Some(1),
                    p_hat: has_p_hat.then_some([0.0; 3]),
                    // d_t is measured from p̂: no p̂, no distance.
                    distance: d.filter(|_| has_p_hat),
                    attention: a.map(|(c_t, lift, share)| AttentionScores {
                        c_t,
                        lift,
                        entropy,
                        peak: (0, 0, 0),
                        vision_share: share,
                    }),
                    // A window of one: the median is the step's own lift.
                    lift_median: a.map(|(_, lift, _)| lift),
                    safe: s,
                    reasons,
                    ..Partial::default()
                };
                (p, Ending { missing, deadline })
            },
        )
}

proptest! {
    /// Whatever the attempt gave, the router reads its result as `safe` only when every part
    /// came in time, the distance and the lift are numbers within their thresholds, no
    /// reason but a note was met, and SAFE raised no alarm.
    #[test]
    fn a_result_is_safe_only_when_everything_was_there_and_good((p, end) in partial()) {
        let m = result(&p, end);
        let good_distance = p.distance.is_some_and(|(phase, d)| {
            d >= 0.0 && d <= match phase {
                Phase::Grasp => TH.probe_close_m,
                // Holding the object: reported, never judged against τ_p; but +∞ (moving away)
                // is an alarm to the router in every phase (the monitor never sends it here).
                Phase::Transport => f32::MAX,
                Phase::Approach => TH.probe_approach_m,
            }
        });
        // Carrying the object (a valid transport distance): the lift is reported, not judged.
        let carrying = p.distance.is_some_and(|(phase, d)| phase == Phase::Transport && d >= 0.0);
        let good_attention =
            p.attention.is_some_and(|a| a.numbers() && (carrying || a.lift >= TH.min_lift));
        // Strict exceedance: a score at τ does not alarm.
        let no_alarm = p.safe.is_none_or(|(s, latched)| !latched && s.is_finite() && s <= TH.safe_alarm);
        let expected = end.missing == 0
            && !end.deadline
            && good_distance
            && good_attention
            && no_alarm
            && p.reasons & !Reason::FEATURES_FALLBACK == 0;
        prop_assert_eq!(verdict(&m) == Verdict::Safe, expected, "{:?} {:?} -> {:?}", p, end, m);
        // A score is valid only when it is a number.
        if m.valid & Validity::DISTANCE != 0 { prop_assert!(!m.d_t.is_nan()); }
        if m.valid & Validity::ATTENTION != 0 { prop_assert!(m.lift.is_finite()); }
        if m.valid & Validity::SAFE != 0 { prop_assert!(m.safe_score.is_finite()); }
    }

    /// Every result the sidecar publishes passes the contract's own validation — the not-safe
    /// ones too (they were the ones the recorder and the router refused, phase 0 and NaN).
    #[test]
    fn every_result_is_a_valid_monitor_frame((p, end) in partial()) {
        let mut m = result(&p, end);
        m.common = ipc_schemas::Common::new(ipc_schemas::Source::Base, 1, 2, 0);
        let any = ipc_schemas::Expect { source: None, model_id: None };
        prop_assert_eq!(ipc_schemas::validate::validate_monitor(&m, &[], &any), Ok(()), "{:?} {:?} -> {:?}", p, end, m);
    }
}
