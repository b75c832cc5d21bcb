//! How a step ends: approved (a command, then the decision), shadow (the decision records what
//! would have happened), early — out of time, superseded or its episode over (a hold, not
//! latched) —, refused under a latched stop, or
//! refused at once because the stop was already latched. Every way out goes through `finish`,
//! which accounts the step's cost and emits its only decision.

use ipc_schemas::{Decision, Reason, Source, Stage, StageOutcome, Verdict};

use super::cost::StepSummary;
use super::decisions::{AlertKind, DecisionRecord, LatchCause, ShadowEstimate, Trail};
use super::machine::Router;
use super::step::{close, ChunkMeta, CommandSpec, EarlyEnd};
use super::store::Identity;
use super::verdict::{Judgement, Response};
use super::CommandSink;

/// How a step ends.
#[derive(Clone, Copy, Debug)]
pub(super) struct Finish {
    decision: Decision,
    would_have: Decision,
    estimate: Option<ShadowEstimate>,
    /// The attempt decided on, and the digest of the chunk the command came from.
    on: Option<(Identity, u64)>,
    commanded: bool,
    /// Why the stop is latched at this step, if it is.
    latch: Option<LatchCause>,
    reasons: u32,
}

/// The decision a step resolved in `stage` takes.
fn stage_decision(stage: Stage) -> Decision {
    match stage {
        Stage::Check => Decision::Approve,
        Stage::Repeat => Decision::Repeat,
        Stage::Fallback => Decision::Fallback,
        Stage::Strong => Decision::Strong,
        Stage::Refuse => Decision::Refuse,
    }
}

/// Whether a decision names a purification stage (the step went to the hierarchy).
fn is_stage(d: Decision) -> bool {
    matches!(d, Decision::Repeat | Decision::Fallback | Decision::Strong)
}

impl Router {
    /// A chunk command stays valid while its executed rows run, plus the slack.
    pub(super) fn valid_until(&self, now: u64, meta: &ChunkMeta) -> u64 {
        let exec_ns = meta.period_ns.saturating_mul(meta.shape.exec as u64);
        now.saturating_add(exec_ns)
            .saturating_add(self.cfg.deadlines.valid_slack_ns)
    }

    /// Commands the chunk in `bufs.work` and ends the step with the stage's decision.
    /// The command carries the digest of `meta`'s chunk, the one it came from, and `purified`
    /// says how it was changed (see [`CommandSpec`]).
    pub(super) fn approve(
        &mut self,
        now: u64,
        meta: ChunkMeta,
        produced_by: Source,
        purified: u32,
        sink: &mut dyn CommandSink,
    ) {
        let valid_until_ns = self.valid_until(now, &meta);
        let Some(st) = self.step.as_mut() else {
            return;
        };
        let unjudged = st.stage == Stage::Strong && !self.cfg.hierarchy.strong_monitored;
        if unjudged && self.heard != Some((st.episode, st.step)) {
            // No result for any attempt of the step: the sidecar is silent, and a silent
            // sidecar approves nothing, not even through a stage that needs no result.
            return self.latch(now, LatchCause::SidecarDead, sink);
        }
        close(st, StageOutcome::Resolved, now);
        let decision = match st.stage {
            Stage::Check if purified != 0 => Decision::ApprovePurified,
            stage => stage_decision(stage),
        };
        let spec = CommandSpec {
            purified,
            ..CommandSpec::of(&meta, produced_by, st.stage, valid_until_ns)
        };
        let header = spec.header(now);
        sink.command(&header, &self.bufs.work[..meta.shape.len()]);
        self.counters.commands += 1;
        let fin = Finish {
            decision,
            would_have: decision,
            estimate: None,
            on: Some((meta.id, meta.digest)),
            commanded: true,
            latch: None,
            reasons: 0,
        };
        self.finish(now, fin, sink);
    }

    /// A shadow step ends at its check with what the router would have done: its first move,
    /// and for a step it would have sent to the hierarchy, how far it can tell the rest.
    pub(super) fn finish_shadow(
        &mut self,
        now: u64,
        j: Judgement,
        chunk: Option<ChunkMeta>,
        sink: &mut dyn CommandSink,
    ) {
        let escalation = stage_decision(self.next_stage(Stage::Check));
        let (would_have, stop) = match j.response() {
            Response::Approve => (Decision::Approve, None),
            Response::Repair => match chunk.and_then(|m| self.repair_speed(now, &m)) {
                Some(_) => (Decision::ApprovePurified, None),
                None => (escalation, None),
            },
            Response::Alarm => (Decision::Refuse, Some(LatchCause::SafeAlarm)),
            Response::Refuse => (Decision::Refuse, Some(LatchCause::Violation)),
            Response::Escalate => (escalation, None),
        };
        if let Some(cause) = stop {
            self.alert(now, AlertKind::WouldHaveStopped(cause), sink);
        }
        let sent = stop.is_none() && is_stage(would_have);
        let estimate = sent.then(|| self.shadow_estimate(now));
        let Some(st) = self.step.as_mut() else {
            return;
        };
        close(st, StageOutcome::Resolved, now);
        let fin = Finish {
            decision: Decision::Approve,
            would_have,
            estimate,
            on: chunk.map(|m| (m.id, m.digest)),
            commanded: st.shadow_commanded,
            latch: None,
            reasons: 0,
        };
        self.finish(now, fin, sink);
    }

    /// What the hierarchy would have done with the step's judged attempt, as far as it can be
    /// told without new model output (see [`ShadowEstimate`]). Nothing is commanded and no
    /// stage is accounted, so shadow steps leave the p_i estimates alone.
    fn shadow_estimate(&mut self, now: u64) -> ShadowEstimate {
        let (repeat, fallback, strong) = {
            let h = &self.cfg.hierarchy;
            (h.repeat_max > 0, h.fallback, h.strong)
        };
        let fallback_resolves = if fallback {
            match self.fallback_proposal(now) {
                Ok(_) => Some(true),
                Err(StageOutcome::Escalated) => Some(false),
                Err(_) => None,
            }
        } else {
            None
        };
        let resolves = fallback_resolves == Some(true);
        ShadowEstimate {
            repeat_would_run: repeat,
            fallback_resolves,
            strong_would_run: strong && !resolves,
            if_unresolved: if resolves {
                Decision::Fallback
            } else {
                Decision::Refuse
            },
        }
    }

    /// The step ends before any stage resolved it: a safe stop (a hold), not latched.
    pub(super) fn end_early(&mut self, now: u64, why: EarlyEnd, sink: &mut dyn CommandSink) {
        let Some(st) = self.step.as_mut() else {
            return;
        };
        let (outcome, reason) = match why {
            EarlyEnd::OutOfTime | EarlyEnd::Superseded => {
                (StageOutcome::TimedOut, Reason::DEADLINE_MISSED)
            }
            EarlyEnd::EpisodeOver => (StageOutcome::Failed, Reason::MISSING_INPUT),
        };
        close(st, outcome, now);
        st.reasons |= reason;
        let (shadow, shadow_commanded) = (st.shadow, st.shadow_commanded);
        match why {
            EarlyEnd::OutOfTime => self.counters.step_timeouts += 1,
            EarlyEnd::Superseded => {
                self.counters.step_timeouts += 1;
                self.counters.superseded += 1;
            }
            EarlyEnd::EpisodeOver => self.counters.episode_ended += 1,
        }
        let commanded = if shadow {
            shadow_commanded
        } else {
            self.command_hold(now, sink)
        };
        let fin = Finish {
            decision: if shadow {
                Decision::Approve
            } else {
                Decision::Refuse
            },
            would_have: Decision::Refuse,
            estimate: None,
            on: None,
            commanded,
            latch: None,
            reasons: 0,
        };
        self.finish(now, fin, sink);
    }

    /// The step in progress meets a latched stop.
    pub(super) fn finish_refused(
        &mut self,
        now: u64,
        cause: LatchCause,
        commanded: bool,
        sink: &mut dyn CommandSink,
    ) {
        let Some(st) = self.step.as_mut() else {
            return;
        };
        if st.stage != Stage::Refuse {
            let outcome = match cause {
                LatchCause::Operator | LatchCause::SidecarDead => StageOutcome::Failed,
                _ => StageOutcome::Escalated,
            };
            close(st, outcome, now);
            st.stage = Stage::Refuse;
            st.stage_started_ns = now;
        }
        close(st, StageOutcome::Resolved, now);
        let fin = Finish {
            decision: Decision::Refuse,
            would_have: Decision::Refuse,
            estimate: None,
            on: None,
            commanded,
            latch: Some(cause),
            reasons: cause.reasons(),
        };
        self.finish(now, fin, sink);
    }

    /// Emits the step's one decision and accounts its cost.
    fn finish(&mut self, now: u64, fin: Finish, sink: &mut dyn CommandSink) {
        let Some(st) = self.step.take() else {
            return;
        };
        let (verdict, triggered, reasons, violations, worst) = match st.first {
            Some(j) => (j.verdict, j.triggered, j.reasons, j.violations, j.worst),
            None => (Verdict::Uncertain, false, Reason::MISSING_INPUT, 0, None),
        };
        // A shadow step never runs a stage; it counts as sent to purification when the
        // router would have sent it there.
        let purified = st.uses.iter().any(|u| u.reached) || st.shadow && is_stage(fin.would_have);
        let cost = self.cost.record(&StepSummary {
            episode: st.episode,
            step: st.step,
            triggered,
            flagged: verdict != Verdict::Safe,
            purified,
            // A check that never judged took the step's whole life (it ended at the check).
            check_ns: match st.first {
                Some(_) => st.check_ns,
                None => now.saturating_sub(st.started_ns),
            },
            forward_ns: st.forward_ns,
            stages: st.uses,
        });
        let (id, digest) = fin.on.unwrap_or((
            Identity {
                episode: st.episode,
                step: st.step,
                attempt: 0,
                source: Source::Base,
            },
            st.digest,
        ));
        self.counters.steps += 1;
        sink.decision(&DecisionRecord {
            episode: st.episode,
            step: st.step,
            attempt: id.attempt,
            source: id.source,
            t_capture_ns: st.t_capture_ns,
            t_decided_ns: now,
            chunk_digest: digest,
            decision: fin.decision,
            verdict,
            triggered,
            reasons: reasons | st.reasons | fin.reasons,
            violations,
            worst,
            shadow: st.shadow,
            would_have: fin.would_have,
            shadow_estimate: fin.estimate,
            latched: fin.latch.is_some(),
            latch: fin.latch,
            commanded: fin.commanded,
            trail: st.trail,
            cost,
        });
    }

    /// A step that arrives while the stop is latched: refused at once, nothing commanded.
    pub(super) fn decide_latched(
        &mut self,
        now: u64,
        id: Identity,
        t_capture_ns: u64,
        digest: u64,
        cause: LatchCause,
        sink: &mut dyn CommandSink,
    ) {
        let mut trail = Trail::default();
        trail.push(Stage::Refuse, StageOutcome::Resolved, 0);
        self.counters.steps += 1;
        sink.decision(&DecisionRecord {
            episode: id.episode,
            step: id.step,
            attempt: 0,
            source: Source::Base,
            t_capture_ns,
            t_decided_ns: now,
            chunk_digest: digest,
            decision: Decision::Refuse,
            verdict: Verdict::Uncertain,
            triggered: false,
            reasons: cause.reasons(),
            violations: 0,
            worst: None,
            shadow: self.shadow,
            would_have: Decision::Refuse,
            shadow_estimate: None,
            latched: true,
            latch: Some(cause),
            commanded: false,
            trail,
            cost: self.cost.peek(),
        });
    }
}
