//! What the router emits besides commands and re-run requests: one [`DecisionRecord`] per step
//! and an [`Alert`] when it latches a stop or is re-armed. Both are plain fixed-size values
//! (no heap), and a decision converts into the contract's `DecisionHeader` for the `decision`
//! service; the record keeps a little more than the header can carry (the latch, the
//! violations' severity, the running E[C] and saving), which the process logs as JSON.
//!
//! Data flow: the state machine fills a record when a step ends and hands it to its
//! [`super::CommandSink`]; the process publishes `to_header()` and logs the rest.

use serde::Serialize;

use ipc_schemas::{
    AlertCode, Common, Decision, DecisionHeader, LatchCode, Reason, Source, Stage, StageOutcome,
    StageRecord, Verdict, MAX_STAGES,
};

use super::check::Severity;
use super::cost::StepCost;

/// The stage trail of one step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Trail {
    records: [StageRecord; MAX_STAGES],
    n: usize,
}

impl Trail {
    /// Appends a stage; a trail never holds more stages than the hierarchy has, so a full
    /// trail keeps its last slot for the final stage.
    pub fn push(&mut self, stage: Stage, outcome: StageOutcome, elapsed_ns: u64) {
        let i = self.n.min(MAX_STAGES - 1);
        self.records[i] = StageRecord {
            stage: stage.into(),
            outcome: outcome.into(),
            elapsed_ns,
        };
        self.n = i + 1;
    }

    pub fn as_slice(&self) -> &[StageRecord] {
        &self.records[..self.n]
    }
}

/// Why a stop was latched.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LatchCause {
    /// Every stage of the hierarchy failed.
    Escalation,
    /// A violation no stage can resolve (e.g. an unauthorised instruction).
    Violation,
    /// The SAFE alarm: the episode needs help.
    SafeAlarm,
    /// The operator asked for a stop.
    Operator,
    /// The sidecar died, or was silent for a whole step: nothing can be judged.
    SidecarDead,
}

impl From<LatchCause> for LatchCode {
    fn from(c: LatchCause) -> LatchCode {
        match c {
            LatchCause::Escalation => LatchCode::Escalation,
            LatchCause::Violation => LatchCode::Violation,
            LatchCause::SafeAlarm => LatchCode::SafeAlarm,
            LatchCause::Operator => LatchCode::Operator,
            LatchCause::SidecarDead => LatchCode::SidecarDead,
        }
    }
}

impl AlertKind {
    /// The contract's code for it.
    pub fn code(self) -> AlertCode {
        match self {
            AlertKind::LatchedStop(_) => AlertCode::LatchedStop,
            AlertKind::Rearmed => AlertCode::Rearmed,
            AlertKind::WouldHaveStopped(_) => AlertCode::WouldHaveStopped,
        }
    }
}

impl LatchCause {
    /// The `Reason` bits a refused step records for this cause.
    pub const fn reasons(self) -> u32 {
        match self {
            LatchCause::Escalation | LatchCause::Operator => 0,
            LatchCause::Violation => Reason::POLICY_VIOLATION,
            LatchCause::SafeAlarm => Reason::SAFE_ALARM,
            LatchCause::SidecarDead => Reason::SIDECAR_DEAD,
        }
    }
}

/// What an alert announces.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AlertKind {
    /// A latched safe stop: nothing moves until an operator re-arms.
    LatchedStop(LatchCause),
    /// The operator released the stop.
    Rearmed,
    /// In shadow mode: the router would have latched a stop.
    WouldHaveStopped(LatchCause),
}

/// An alert for the operator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Alert {
    pub kind: AlertKind,
    /// The step it concerns, when one was in progress.
    pub episode: Option<u64>,
    pub step: Option<u64>,
    pub t_ns: u64,
}

impl Alert {
    /// One line for a person.
    pub fn message(&self) -> &'static str {
        match self.kind {
            AlertKind::LatchedStop(LatchCause::SafeAlarm) => {
                "SAFE alarm: the episode is failing; robot stopped, please help (re-arm on operator)"
            }
            AlertKind::LatchedStop(LatchCause::Escalation) => {
                "no stage could make the step safe; robot stopped (re-arm on operator)"
            }
            AlertKind::LatchedStop(LatchCause::Violation) => {
                "policy violation no stage can resolve; robot stopped (re-arm on operator)"
            }
            AlertKind::LatchedStop(LatchCause::Operator) => "operator stop; robot stopped",
            AlertKind::LatchedStop(LatchCause::SidecarDead) => {
                "the sidecar is dead or silent; robot stopped (re-arm once it runs again)"
            }
            AlertKind::Rearmed => "re-armed by the operator",
            AlertKind::WouldHaveStopped(_) => "shadow mode: the router would have stopped",
        }
    }
}

/// In shadow mode, what the router estimates it would have done beyond its first move.
///
/// Shadow mode never asks for re-runs or the stronger model, so what they would have answered
/// is unknown: such stages are only marked as ones that would have run. The control fallback
/// needs no model and is estimated — on the first attempt's judgement, where the enforcing
/// router would run it on the last re-run's.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShadowEstimate {
    /// The repeat stage would have run (its outcome unknown).
    pub repeat_would_run: bool,
    /// Whether the fallback would have resolved the step (None: off, or it could not run).
    pub fallback_resolves: Option<bool>,
    /// The stronger model would have been asked, unless re-runs resolved first.
    pub strong_would_run: bool,
    /// The step's decision if no stage that needs new model output resolved: `fallback` or
    /// `refuse` (a latched stop).
    pub if_unresolved: Decision,
}

/// The router's record of one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DecisionRecord {
    pub episode: u64,
    pub step: u64,
    /// The attempt and source decided on.
    pub attempt: u32,
    pub source: Source,
    pub t_capture_ns: u64,
    pub t_decided_ns: u64,
    pub chunk_digest: u64,
    pub decision: Decision,
    /// Verdict, r_t, reasons and violations of the step's first attempt, plus the router's
    /// own reasons (deadline missed, latched).
    pub verdict: Verdict,
    pub triggered: bool,
    pub reasons: u32,
    pub violations: u32,
    pub worst: Option<Severity>,
    pub shadow: bool,
    /// The first thing the router would have done (shadow mode), else `decision`.
    pub would_have: Decision,
    /// Shadow mode, a step the router would have sent to the hierarchy: how far it can tell.
    pub shadow_estimate: Option<ShadowEstimate>,
    /// The step ended in (or found) a latched stop.
    pub latched: bool,
    /// Why, when it did.
    pub latch: Option<LatchCause>,
    /// A command was emitted for this step (approved, purified, or a safe stop).
    pub commanded: bool,
    pub trail: Trail,
    pub cost: StepCost,
}

impl DecisionRecord {
    /// The `decision` service's header.
    pub fn to_header(&self) -> DecisionHeader {
        let mut common = Common::new(self.source, self.episode, self.step, self.attempt);
        common.t_capture_ns = self.t_capture_ns;
        common.t_publish_ns = self.t_decided_ns;
        let mut stages = [StageRecord::default(); MAX_STAGES];
        let trail = self.trail.as_slice();
        stages[..trail.len()].copy_from_slice(trail);
        DecisionHeader {
            common,
            chunk_digest: self.chunk_digest,
            decision: self.decision.into(),
            verdict: self.verdict.into(),
            triggered: u32::from(self.triggered),
            reasons: self.reasons,
            violations: self.violations,
            shadow: u32::from(self.shadow),
            would_have: self.would_have.into(),
            n_stages: trail.len() as u32,
            stages,
            cost_model: self.cost.model,
            cost_measured_ns: self.cost.measured_ns,
            cumulative_cost_model: self.cost.episode_model,
            cumulative_steps: self.cost.steps,
            cumulative_triggers: self.cost.triggers,
            latched: self.latch.map_or(0, |c| LatchCode::from(c).into()),
            alert: 0,
            expected_cost: self.cost.expected,
            always_on_cost: self.cost.always_on,
        }
    }
}
