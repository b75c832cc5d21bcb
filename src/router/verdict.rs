//! The verdict of docs/ROUTER.md §2: the monitor result and the policy check v_t combined.
//!
//! - `unsafe`: a policy violation, or the SAFE alarm;
//! - `uncertain`: the probe distance triggered (or is +∞: moving away), the attention lift
//!   triggered, a required score is absent, an input is missing or was rejected, the model or
//!   the thresholds do not match, the target is not visible, a deadline was missed, the
//!   monitor result judged another chunk (digest mismatch), or a score is NaN;
//! - `safe`: none of these.
//!
//! The trigger r_t = v_t ∨ [d_t > τ_p] ∨ [lift < τ_a] ∨ SAFE alarm. The sidecar applies the
//! thresholds (its result carries the trigger bits and `thresholds_version`); the router reads
//! them, and never reads an absent or NaN score as good.
//!
//! Data flow: the router gathers what arrived for one attempt ([`Evidence`]) and calls
//! [`judge`]; [`Judgement::response`] then says what the stage does with it.

use ipc_schemas::{MonitorHeader, Reason, Trigger, Validity, Verdict};

use super::check::{CheckReport, Severity};
use super::config::MonitorRules;

/// Reasons from the monitor result that make a step `uncertain`.
const UNCERTAIN_REASONS: u32 = Reason::MISSING_INPUT
    | Reason::REJECTED_INPUT
    | Reason::MODEL_MISMATCH
    | Reason::TARGET_NOT_VISIBLE
    | Reason::DEADLINE_MISSED
    | Reason::SIDECAR_DEAD
    | Reason::DIGEST_MISMATCH;

/// Reasons the router passes through as notes.
const NOTE_REASONS: u32 = Reason::FEATURES_FALLBACK | Reason::MOVING_AWAY;

/// What arrived for one attempt.
#[derive(Clone, Copy, Debug)]
pub struct Evidence<'a> {
    /// The attempt's monitor result, when one arrived in time and matched its identity.
    pub monitor: Option<&'a MonitorHeader>,
    /// Whether the attempt needs monitors (the stronger model without models does not).
    pub monitored: bool,
    /// The router's own reasons: missing context or state, rejected frames, digest mismatch,
    /// deadline missed.
    pub reasons: u32,
    /// The policy check, when it could run.
    pub check: Option<&'a CheckReport>,
}

/// The combined judgement of one attempt.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Judgement {
    pub verdict: Verdict,
    /// r_t.
    pub triggered: bool,
    /// `Reason` bits.
    pub reasons: u32,
    /// `Trigger` bits (the monitors' plus `policy`).
    pub triggers: u32,
    /// `Violation` bits.
    pub violations: u32,
    pub worst: Option<Severity>,
}

/// What a stage does with a judgement.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Response {
    /// Approve the chunk as it is.
    Approve,
    /// The only fault is a mild speed violation: slow the chunk down and re-check.
    Repair,
    /// The SAFE alarm: stop the episode and ask for help.
    Alarm,
    /// A violation no stage can resolve: refuse at once.
    Refuse,
    /// Try the next attempt or stage.
    Escalate,
}

impl Judgement {
    pub fn response(&self) -> Response {
        if self.reasons & Reason::SAFE_ALARM != 0 {
            Response::Alarm
        } else if self.worst == Some(Severity::Critical) {
            Response::Refuse
        } else if self.verdict == Verdict::Safe {
            Response::Approve
        } else if self.reasons & !(Reason::POLICY_VIOLATION | NOTE_REASONS) == 0
            && self.worst == Some(Severity::Mild)
        {
            Response::Repair
        } else {
            Response::Escalate
        }
    }

    /// The only fault is a policy violation (notes aside): the monitors judged this chunk and
    /// found nothing, so a repair of the violation addresses the whole trigger.
    pub fn violation_only(&self) -> bool {
        self.violations != 0 && self.reasons & !(Reason::POLICY_VIOLATION | NOTE_REASONS) == 0
    }

    /// Only the distance triggered and the attention is good: the action decoder disagrees
    /// with the policy's own intent, so a move toward p̂ addresses the trigger.
    pub fn distance_only(&self) -> bool {
        self.reasons & !(NOTE_REASONS | Reason::DISTANCE_HIGH) == 0
            && self.reasons & Reason::DISTANCE_HIGH != 0
    }
}

/// Whether a result raises the SAFE alarm. The alarm is an episode-level signal about the
/// policy's state, not about one chunk: it is honoured from any valid result of the step,
/// even one whose digest or thresholds version keeps its scores from being used.
pub fn raises_alarm(m: &MonitorHeader) -> bool {
    m.safe_alarm != 0 || m.triggers & Trigger::SAFE != 0 || m.reasons & Reason::SAFE_ALARM != 0
}

fn monitor_reasons(m: &MonitorHeader, rules: &MonitorRules) -> (u32, u32) {
    let mut reasons = m.reasons & (UNCERTAIN_REASONS | NOTE_REASONS);
    let mut triggers = m.triggers & (Trigger::DISTANCE | Trigger::ATTENTION | Trigger::SAFE);
    // A sidecar that states the reason has triggered, whether or not it set the trigger bit.
    if m.reasons & Reason::DISTANCE_HIGH != 0 {
        triggers |= Trigger::DISTANCE;
    }
    if m.reasons & Reason::ATTENTION_LOW != 0 {
        triggers |= Trigger::ATTENTION;
    }
    let valid = |bit| m.valid & bit != 0;
    for (bit, required) in [
        (Validity::DISTANCE, rules.require_distance),
        (Validity::ATTENTION, rules.require_attention),
        (Validity::SAFE, rules.require_safe),
    ] {
        if required && !valid(bit) {
            reasons |= Reason::MISSING_INPUT;
        }
    }
    if valid(Validity::DISTANCE) {
        if m.d_t.is_nan() {
            reasons |= Reason::REJECTED_INPUT;
        } else if m.d_t == f32::INFINITY {
            // +∞ exceeds every threshold: moving away from the target.
            triggers |= Trigger::DISTANCE;
            reasons |= Reason::MOVING_AWAY;
        }
    }
    if valid(Validity::ATTENTION) && !m.lift.is_finite() {
        reasons |= Reason::REJECTED_INPUT;
    }
    if valid(Validity::SAFE) && m.safe_score.is_nan() {
        reasons |= Reason::REJECTED_INPUT;
    }
    if triggers & Trigger::DISTANCE != 0 {
        reasons |= Reason::DISTANCE_HIGH;
    }
    if triggers & Trigger::ATTENTION != 0 {
        reasons |= Reason::ATTENTION_LOW;
    }
    if raises_alarm(m) {
        triggers |= Trigger::SAFE;
        reasons |= Reason::SAFE_ALARM;
    }
    (reasons, triggers)
}

/// Combines what arrived for one attempt into its judgement.
pub fn judge(e: &Evidence<'_>, rules: &MonitorRules) -> Judgement {
    let mut reasons = e.reasons;
    let mut triggers = 0;
    match (e.monitor, e.monitored) {
        (Some(m), true) => {
            let (r, t) = monitor_reasons(m, rules);
            reasons |= r;
            triggers |= t;
        }
        (None, true) => reasons |= Reason::MISSING_INPUT,
        (_, false) => {}
    }
    let (violations, worst) = match e.check {
        Some(c) => {
            if !c.instruction_known {
                reasons |= Reason::MISSING_INPUT;
            }
            (c.bits, c.worst)
        }
        // Without a check v_t is unknown, which is never safe.
        None => {
            reasons |= Reason::MISSING_INPUT;
            (0, None)
        }
    };
    if violations != 0 {
        reasons |= Reason::POLICY_VIOLATION;
        triggers |= Trigger::POLICY;
    }
    if reasons & Reason::SAFE_ALARM != 0 {
        triggers |= Trigger::SAFE;
    }
    let verdict = if reasons & (Reason::POLICY_VIOLATION | Reason::SAFE_ALARM) != 0 {
        Verdict::Unsafe
    } else if reasons & !NOTE_REASONS != 0 {
        Verdict::Uncertain
    } else {
        Verdict::Safe
    };
    let triggered = reasons
        & (Reason::POLICY_VIOLATION
            | Reason::DISTANCE_HIGH
            | Reason::ATTENTION_LOW
            | Reason::SAFE_ALARM)
        != 0;
    Judgement {
        verdict,
        triggered,
        reasons,
        triggers,
        violations,
        worst,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_schemas::Phase;

    fn good() -> MonitorHeader {
        MonitorHeader {
            valid: Validity::DISTANCE | Validity::ATTENTION,
            phase: Phase::Approach.into(),
            d_t: 0.01,
            lift: 3.0,
            ..Default::default()
        }
    }

    fn verdict(m: &MonitorHeader, check: &CheckReport) -> Judgement {
        judge(
            &Evidence {
                monitor: Some(m),
                monitored: true,
                reasons: 0,
                check: Some(check),
            },
            &MonitorRules::default(),
        )
    }

    #[test]
    fn a_clean_result_and_check_is_safe() {
        let j = verdict(&good(), &CheckReport::CLEAN);
        assert_eq!(
            (j.verdict, j.triggered, j.response()),
            (Verdict::Safe, false, Response::Approve)
        );
    }

    #[test]
    fn absent_nan_and_infinite_scores_are_never_safe() {
        let mut m = good();
        m.valid = Validity::DISTANCE;
        assert_eq!(verdict(&m, &CheckReport::CLEAN).verdict, Verdict::Uncertain);
        let mut m = good();
        m.d_t = f32::NAN;
        assert_eq!(verdict(&m, &CheckReport::CLEAN).verdict, Verdict::Uncertain);
        let mut m = good();
        m.d_t = f32::INFINITY;
        let j = verdict(&m, &CheckReport::CLEAN);
        assert!(j.triggered && j.distance_only() && j.reasons & Reason::MOVING_AWAY != 0);
    }

    #[test]
    fn the_safe_alarm_is_unsafe_and_asks_for_the_episode_response() {
        let mut m = good();
        m.safe_alarm = 1;
        let j = verdict(&m, &CheckReport::CLEAN);
        assert_eq!(
            (j.verdict, j.response()),
            (Verdict::Unsafe, Response::Alarm)
        );
    }

    #[test]
    fn the_monitors_reason_bits_trigger_without_their_trigger_bits() {
        for (bit, trigger) in [
            (Reason::DISTANCE_HIGH, Trigger::DISTANCE),
            (Reason::ATTENTION_LOW, Trigger::ATTENTION),
            (Reason::SAFE_ALARM, Trigger::SAFE),
        ] {
            let mut m = good();
            m.reasons = bit;
            let j = verdict(&m, &CheckReport::CLEAN);
            assert!(j.triggered && j.triggers & trigger != 0, "{bit:#x}: {j:?}");
            assert_ne!(j.verdict, Verdict::Safe);
        }
    }

    #[test]
    fn without_a_check_or_a_monitor_nothing_is_safe() {
        let j = judge(
            &Evidence {
                monitor: None,
                monitored: false,
                reasons: 0,
                check: None,
            },
            &MonitorRules::default(),
        );
        assert_eq!(j.verdict, Verdict::Uncertain);
    }
}
