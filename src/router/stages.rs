//! The life of one step: its attempts, the stages they pass through, and its one decision.
//!
//! Data flow: the base VLA's attempt 0 opens a step in the check stage. The step waits for
//! one *pending* attempt at a time — its chunk and, when the attempt is monitored, the monitor
//! result with the same identity — and judges it as soon as both are there, or when the
//! stage's deadline passes with what arrived. A judgement either ends the step (approve,
//! purify, latch) or moves it on: another re-run, the next stage, or refusal. The fallback
//! stage is computed on the spot from the last judged attempt. Every way out of a step goes
//! through `finish`, which emits the step's only decision.

use xxhash_rust::xxh3::xxh3_64_with_seed;

use ipc_schemas::hash::chunk_digest;
use ipc_schemas::validate::validate_action;
use ipc_schemas::{
    ActionHeader, CommandHeader, Common, Decision, Expect, MonitorHeader, Reason, RerunHeader,
    Source, Stage, StageOutcome, Validity, Verdict, MAX_OBJECTS,
};

use super::check::{CheckReport, PolicyChecker};
use super::cost::{StageUse, StepSummary, FALLBACK, REPEAT, STRONG};
use super::machine::Router;
use super::purify::{is_hold, move_toward, repair, Repairs, Scene, Shape};
use super::record::{AlertKind, DecisionRecord, LatchCause, Trail};
use super::store::{start_of, Identity, Store};
use super::transitions::Start;
use super::verdict::{judge, Evidence, Judgement, Response};
use super::Sink;
use crate::kernels::decode::decode_chunk;

/// A chunk that arrived for the pending attempt (its raw values are in `bufs.raw`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct ChunkMeta {
    pub id: Identity,
    pub digest: u64,
    pub shape: Shape,
    pub period_ns: u64,
    pub t_capture_ns: u64,
    pub action_space: u32,
}

/// The attempt a step is waiting for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Pending {
    pub id: Identity,
    pub chunk: Option<ChunkMeta>,
    /// Reasons its action frame was rejected.
    pub frame_reasons: u32,
    /// Reasons its monitor result was rejected.
    pub monitor_reasons: u32,
}

/// The last judged attempt whose chunk decoded (its values are in `bufs.last`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Judged {
    pub meta: ChunkMeta,
    pub judgement: Judgement,
    pub p_hat: Option<[f32; 3]>,
}

/// One step in progress.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct StepState {
    pub episode: u64,
    pub step: u64,
    pub t_capture_ns: u64,
    pub digest: u64,
    pub started_ns: u64,
    pub deadline_ns: u64,
    pub stage: Stage,
    pub stage_started_ns: u64,
    pub stage_deadline_ns: u64,
    pub pending: Option<Pending>,
    pub reruns: u32,
    pub trail: Trail,
    pub first: Option<Judgement>,
    pub last: Option<Judged>,
    pub shadow: bool,
    pub shadow_commanded: bool,
    pub uses: [StageUse; 3],
    pub check_ns: u64,
    /// The router's own reasons (deadline missed).
    pub reasons: u32,
}

/// How a step ends.
#[derive(Clone, Copy, Debug)]
struct Finish {
    decision: Decision,
    would_have: Decision,
    /// The attempt decided on, and the digest of the chunk the command came from.
    on: Option<(Identity, u64)>,
    commanded: bool,
    latched: bool,
    reasons: u32,
}

fn stage_index(stage: Stage) -> Option<usize> {
    match stage {
        Stage::Repeat => Some(REPEAT),
        Stage::Fallback => Some(FALLBACK),
        Stage::Strong => Some(STRONG),
        _ => None,
    }
}

/// Ends the step's current stage in the trail and in its cost record.
fn close(st: &mut StepState, outcome: StageOutcome, now: u64) {
    let elapsed = now.saturating_sub(st.stage_started_ns);
    st.trail.push(st.stage, outcome, elapsed);
    if let Some(i) = stage_index(st.stage) {
        st.uses[i].elapsed_ns += elapsed;
        st.uses[i].resolved |= outcome == StageOutcome::Resolved;
    }
}

/// The scene a chunk of `meta`'s episode executes in, from `start`.
fn scene_for<'a>(
    store: &'a Store,
    checker: &'a PolicyChecker,
    meta: &ChunkMeta,
    start: Start,
) -> Result<Scene<'a>, u32> {
    let ctx = store
        .context(meta.id.source, meta.id.episode)
        .ok_or(Reason::MISSING_INPUT)?;
    let dec = &ctx.decoding;
    if dec.action_dim as usize != meta.shape.dim || dec.action_space != meta.action_space {
        return Err(Reason::REJECTED_INPUT);
    }
    let n = (ctx.n_objects as usize).min(MAX_OBJECTS);
    Ok(Scene {
        checker,
        dec,
        start,
        dt_s: meta.period_ns as f32 * 1e-9,
        instruction: store.instruction(meta.id.episode),
        objects: &ctx.objects[..n],
    })
}

impl Router {
    pub(super) fn is_new_step(&self, id: Identity) -> bool {
        match self.last_started {
            None => true,
            Some((e, s)) => e != id.episode || id.step > s,
        }
    }

    fn pending_mut(&mut self, id: Identity) -> Option<&mut Pending> {
        self.step
            .as_mut()
            .and_then(|s| s.pending.as_mut())
            .filter(|p| p.id == id)
    }

    pub(super) fn on_action(
        &mut self,
        now: u64,
        h: &ActionHeader,
        payload: &[u8],
        sink: &mut dyn Sink,
    ) {
        let Some(id) = Identity::of(&h.common) else {
            self.counters.rejected += 1;
            return;
        };
        let model_id = match id.source {
            Source::Base => self.expect.base_model_id,
            Source::Strong => self.expect.strong_model_id,
            Source::None => None,
        };
        let expect = Expect {
            source: Some(id.source),
            model_id,
        };
        let valid = match id.source {
            Source::None => Err(Reason::REJECTED_INPUT),
            _ => validate_action(h, payload, &self.limits, &expect).map_err(|e| e.reason()),
        };
        if valid.is_err() {
            self.counters.rejected += 1;
        }
        let digest = chunk_digest(&h.common, payload);
        if id.source == Source::Base && id.attempt == 0 && self.is_new_step(id) {
            if self.step.is_some() {
                self.counters.superseded += 1;
                self.step_out_of_time(now, sink);
            }
            self.last_started = Some((id.episode, id.step));
            if let Some(cause) = self.latch {
                return self.decide_latched(now, id, h.common.t_capture_ns, digest, cause, sink);
            }
            self.start_step(now, id, h.common.t_capture_ns, digest);
        }
        let pending = self.step.as_mut().and_then(|s| s.pending.as_mut());
        let Some(p) = pending.filter(|p| p.id == id && p.chunk.is_none() && p.frame_reasons == 0)
        else {
            self.counters.ignored += u64::from(valid.is_ok());
            return;
        };
        match valid {
            Ok([actions, _]) => {
                let shape = Shape {
                    rows: h.chunk_len as usize,
                    exec: h.exec_horizon as usize,
                    dim: h.action_dim as usize,
                };
                for (v, b) in self.bufs.raw.iter_mut().zip(actions.chunks_exact(4)) {
                    *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
                p.chunk = Some(ChunkMeta {
                    id,
                    digest,
                    shape,
                    period_ns: h.control_period_ns,
                    t_capture_ns: h.common.t_capture_ns,
                    action_space: h.action_space,
                });
                self.last_shape = Some((shape, h.control_period_ns));
            }
            Err(r) => p.frame_reasons = r,
        }
        self.shadow_command(now, sink);
        self.try_evaluate(now, sink);
    }

    pub(super) fn on_monitor(
        &mut self,
        now: u64,
        h: &MonitorHeader,
        rejected: u32,
        sink: &mut dyn Sink,
    ) {
        if rejected == 0 {
            self.store.put_monitor(h);
        }
        let Some(id) = Identity::of(&h.common) else {
            return;
        };
        if let Some(p) = self.pending_mut(id) {
            p.monitor_reasons |= rejected;
            self.try_evaluate(now, sink);
        }
    }

    fn start_step(&mut self, now: u64, id: Identity, t_capture_ns: u64, digest: u64) {
        let d = &self.cfg.deadlines;
        let deadline_ns = now.saturating_add(d.step_ns);
        self.step = Some(StepState {
            episode: id.episode,
            step: id.step,
            t_capture_ns,
            digest,
            started_ns: now,
            deadline_ns,
            stage: Stage::Check,
            stage_started_ns: now,
            stage_deadline_ns: now.saturating_add(d.check_ns).min(deadline_ns),
            pending: Some(Pending {
                id,
                chunk: None,
                frame_reasons: 0,
                monitor_reasons: 0,
            }),
            reruns: 0,
            trail: Trail::default(),
            first: None,
            last: None,
            shadow: self.shadow,
            shadow_commanded: false,
            uses: [StageUse::default(); 3],
            check_ns: 0,
            reasons: 0,
        });
    }

    fn try_evaluate(&mut self, now: u64, sink: &mut dyn Sink) {
        let strong_monitored = self.cfg.hierarchy.strong_monitored;
        let ready = self
            .step
            .as_ref()
            .and_then(|s| s.pending.as_ref())
            .is_some_and(|p| {
                let monitored = p.id.source == Source::Base || strong_monitored;
                p.frame_reasons != 0
                    || p.chunk.is_some()
                        && (!monitored
                            || p.monitor_reasons != 0
                            || self.store.monitor(p.id).is_some())
            });
        if ready {
            self.evaluate(now, 0, false, sink);
        }
    }

    /// Decodes and checks the pending chunk into `bufs.work`; (report, reasons, decoded).
    fn check_attempt(&mut self, meta: &ChunkMeta) -> (Option<CheckReport>, u32, bool) {
        let Some(ctx) = self.store.context(meta.id.source, meta.id.episode) else {
            return (None, Reason::MISSING_INPUT, false);
        };
        let len = meta.shape.len();
        let dec = &ctx.decoding;
        let decoded = dec.action_dim as usize == meta.shape.dim
            && dec.action_space == meta.action_space
            && decode_chunk(
                &self.bufs.raw[..len],
                meta.shape.rows,
                dec,
                &mut self.bufs.work[..len],
            )
            .is_ok();
        if !decoded {
            return (None, Reason::REJECTED_INPUT, false);
        }
        let tolerance = self.cfg.deadlines.robot_state_tolerance_ns;
        let Some(robot) = self.store.robot_at(meta.t_capture_ns, tolerance) else {
            return (None, Reason::MISSING_INPUT, true);
        };
        match scene_for(&self.store, &self.checker, meta, start_of(robot)) {
            Ok(scene) => {
                let missing = if scene.instruction.is_none() {
                    Reason::MISSING_INPUT
                } else {
                    0
                };
                match scene.check(&self.bufs.work[..len], meta.shape, &mut self.bufs.trans) {
                    Ok(rep) => (Some(rep), missing, true),
                    Err(_) => (None, missing | Reason::REJECTED_INPUT, true),
                }
            }
            Err(r) => (None, r, true),
        }
    }

    /// Judges the pending attempt with what arrived; returns (judgement, p̂, decoded).
    fn assess(&mut self, p: &Pending, extra: u32) -> (Judgement, Option<[f32; 3]>, bool) {
        let monitored = p.id.source == Source::Base || self.cfg.hierarchy.strong_monitored;
        let mut reasons = extra | p.frame_reasons | p.monitor_reasons;
        let mut monitor = None;
        if let (true, 0, Some(m)) = (monitored, p.monitor_reasons, self.store.monitor(p.id)) {
            let digest_ok = p.chunk.is_some_and(|c| c.digest == m.chunk_digest);
            let thresholds_ok = self
                .expect
                .thresholds_version
                .is_none_or(|v| v == m.thresholds_version);
            if !digest_ok {
                reasons |= Reason::DIGEST_MISMATCH;
            }
            if !thresholds_ok {
                reasons |= Reason::MODEL_MISMATCH;
            }
            if digest_ok && thresholds_ok {
                monitor = Some(*m);
            }
        }
        let (check, decoded) = match p.chunk {
            Some(meta) => {
                let (check, r, decoded) = self.check_attempt(&meta);
                reasons |= r;
                (check, decoded)
            }
            None => (None, false),
        };
        let evidence = Evidence {
            monitor: monitor.as_ref(),
            monitored,
            reasons,
            check: check.as_ref(),
        };
        let p_hat = monitor
            .filter(|m| m.valid & Validity::DISTANCE != 0 && m.p_hat.iter().all(|v| v.is_finite()))
            .map(|m| m.p_hat);
        (judge(&evidence, &self.cfg.monitors), p_hat, decoded)
    }

    /// Slows the judged chunk in `bufs.work` down to the limits (a copy of the original goes
    /// to `bufs.last`); the `Purified` bits on success.
    fn repair_speed(&mut self, meta: &ChunkMeta) -> Option<u32> {
        let len = meta.shape.len();
        self.bufs.last[..len].copy_from_slice(&self.bufs.work[..len]);
        let tolerance = self.cfg.deadlines.robot_state_tolerance_ns;
        let robot = self.store.robot_at(meta.t_capture_ns, tolerance)?;
        let scene = scene_for(&self.store, &self.checker, meta, start_of(robot)).ok()?;
        let work = &mut self.bufs.work[..len];
        repair(
            work,
            meta.shape,
            &scene,
            &mut self.bufs.trans,
            Repairs::SpeedOnly,
        )
        .ok()
    }

    fn evaluate(&mut self, now: u64, extra: u32, timed_out: bool, sink: &mut dyn Sink) {
        let Some(p) = self.step.as_mut().and_then(|s| s.pending.take()) else {
            return;
        };
        let (j, p_hat, decoded) = self.assess(&p, extra);
        let Some(st) = self.step.as_mut() else {
            return;
        };
        if st.stage == Stage::Check {
            st.first = Some(j);
            st.check_ns = now.saturating_sub(st.started_ns);
        }
        if st.shadow {
            return self.finish_shadow(now, j, p.chunk, sink);
        }
        let meta = p.chunk.filter(|_| decoded);
        match (j.response(), meta) {
            (Response::Approve, Some(m)) => {
                return self.approve(now, m, m.id.source, m.digest, 0, sink)
            }
            (Response::Repair, Some(m)) => {
                if let Some(bits) = self.repair_speed(&m) {
                    return self.approve(now, m, m.id.source, m.digest, bits, sink);
                }
            }
            (Response::Alarm, _) => return self.latch(now, LatchCause::SafeAlarm, sink),
            (Response::Refuse, _) => return self.latch(now, LatchCause::Violation, sink),
            (Response::Escalate, Some(_)) => {
                std::mem::swap(&mut self.bufs.work, &mut self.bufs.last);
            }
            _ => {}
        }
        if let (Some(st), Some(m)) = (self.step.as_mut(), meta) {
            st.last = Some(Judged {
                meta: m,
                judgement: j,
                p_hat,
            });
        }
        self.after_failed(now, timed_out, sink);
    }

    /// The attempt did not resolve its stage: re-run again, or move on.
    fn after_failed(&mut self, now: u64, timed_out: bool, sink: &mut dyn Sink) {
        let Some(st) = self.step.as_ref() else {
            return;
        };
        if st.stage == Stage::Repeat && !timed_out && st.reruns < self.cfg.hierarchy.repeat_max {
            let next = st.reruns + 1;
            self.send_rerun(now, Source::Base, next, sink);
        } else {
            let outcome = if timed_out {
                StageOutcome::TimedOut
            } else {
                StageOutcome::Escalated
            };
            self.escalate(now, outcome, sink);
        }
    }

    /// The first enabled stage after `from`.
    fn next_stage(&self, from: Stage) -> Stage {
        let h = &self.cfg.hierarchy;
        [
            (Stage::Repeat, h.repeat_max > 0),
            (Stage::Fallback, h.fallback),
            (Stage::Strong, h.strong),
            (Stage::Refuse, true),
        ]
        .into_iter()
        .filter(|&(s, on)| on && u32::from(s) > u32::from(from))
        .map(|(s, _)| s)
        .next()
        .unwrap_or(Stage::Refuse)
    }

    fn escalate(&mut self, now: u64, outcome: StageOutcome, sink: &mut dyn Sink) {
        let Some(from) = self.step.as_ref().map(|s| s.stage) else {
            return;
        };
        let next = self.next_stage(from);
        let Some(st) = self.step.as_mut() else {
            return;
        };
        close(st, outcome, now);
        st.stage = next;
        st.stage_started_ns = now;
        if let Some(i) = stage_index(next) {
            st.uses[i].reached = true;
        }
        match next {
            Stage::Repeat => self.send_rerun(now, Source::Base, 1, sink),
            Stage::Fallback => self.run_fallback(now, sink),
            Stage::Strong => self.send_rerun(now, Source::Strong, 0, sink),
            _ => self.latch(now, LatchCause::Escalation, sink),
        }
    }

    fn send_rerun(&mut self, now: u64, source: Source, attempt: u32, sink: &mut dyn Sink) {
        let (d, h) = (&self.cfg.deadlines, &self.cfg.hierarchy);
        let Some(st) = self.step.as_mut() else {
            return;
        };
        let budget = if source == Source::Strong {
            d.strong_ns
        } else {
            d.repeat_ns
        };
        st.stage_deadline_ns = now.saturating_add(budget).min(st.deadline_ns);
        let id = Identity {
            episode: st.episode,
            step: st.step,
            attempt,
            source,
        };
        st.pending = Some(Pending {
            id,
            chunk: None,
            frame_reasons: 0,
            monitor_reasons: 0,
        });
        if source == Source::Base {
            st.reruns = attempt;
            st.uses[REPEAT].reruns += 1;
        }
        let mut key = [0u8; 24];
        key[..8].copy_from_slice(&id.episode.to_le_bytes());
        key[8..16].copy_from_slice(&id.step.to_le_bytes());
        key[16..20].copy_from_slice(&attempt.to_le_bytes());
        key[20..].copy_from_slice(&u32::from(source).to_le_bytes());
        let mut common = Common::new(source, id.episode, id.step, attempt);
        common.t_capture_ns = st.t_capture_ns;
        common.t_publish_ns = now;
        let header = RerunHeader {
            common,
            observation: ipc_schemas::ObservationMode::from(h.observation).into(),
            sampling: ipc_schemas::Sampling::from(h.sampling).into(),
            temperature: h.temperature,
            reserved: 0,
            seed: xxh3_64_with_seed(&key, h.seed),
            deadline_ns: st.stage_deadline_ns,
        };
        self.counters.reruns += 1;
        sink.rerun(&header);
    }

    /// The control fallback: resolved only by a proposal that passes the policy and is not a
    /// hold.
    fn run_fallback(&mut self, now: u64, sink: &mut dyn Sink) {
        let last = self.step.as_ref().and_then(|s| s.last);
        let robot = self.store.latest_robot().copied();
        let (Some(last), Some(robot)) = (last, robot) else {
            return self.escalate(now, StageOutcome::Failed, sink);
        };
        let meta = last.meta;
        let Ok(scene) = scene_for(&self.store, &self.checker, &meta, start_of(&robot)) else {
            return self.escalate(now, StageOutcome::Failed, sink);
        };
        let (shape, len) = (meta.shape, meta.shape.len());
        let (work, trans) = (&mut self.bufs.work[..len], &mut self.bufs.trans);
        let j = last.judgement;
        let proposal = if j.violations != 0 {
            work.copy_from_slice(&self.bufs.last[..len]);
            repair(work, shape, &scene, trans, Repairs::All)
                .ok()
                .map(|bits| (bits, meta.digest))
        } else if let (true, Some(target)) = (j.distance_only(), last.p_hat) {
            let limit = self.checker.linear_limit(scene.start.position, target);
            let speed =
                self.cfg.purify.fallback_speed_m_s.min(limit) * self.cfg.purify.speed_margin;
            move_toward(work, shape, &scene, target, speed * scene.dt_s);
            let passes = scene.check(work, shape, trans).is_ok_and(|r| r.passes());
            passes.then_some((ipc_schemas::Purified::SUPPRESSED, 0))
        } else {
            None
        };
        let resolved = proposal.filter(|_| !is_hold(work, shape, &scene, trans));
        match resolved {
            Some((bits, digest)) => self.approve(now, meta, Source::None, digest, bits, sink),
            None => self.escalate(now, StageOutcome::Escalated, sink),
        }
    }

    /// Commands the chunk in `bufs.work` and ends the step with the stage's decision.
    fn approve(
        &mut self,
        now: u64,
        meta: ChunkMeta,
        produced_by: Source,
        digest: u64,
        purified: u32,
        sink: &mut dyn Sink,
    ) {
        let slack = self.cfg.deadlines.valid_slack_ns;
        let Some(st) = self.step.as_mut() else {
            return;
        };
        close(st, StageOutcome::Resolved, now);
        let decision = match st.stage {
            Stage::Check if purified != 0 => Decision::ApprovePurified,
            Stage::Check => Decision::Approve,
            Stage::Repeat => Decision::Repeat,
            Stage::Fallback => Decision::Fallback,
            Stage::Strong => Decision::Strong,
            Stage::Refuse => Decision::Refuse,
        };
        let shape = meta.shape;
        let mut common = Common::new(produced_by, st.episode, st.step, meta.id.attempt);
        common.t_capture_ns = meta.t_capture_ns;
        common.t_publish_ns = now;
        let exec_ns = meta.period_ns.saturating_mul(shape.exec as u64);
        let header = CommandHeader {
            common,
            chunk_digest: digest,
            valid_until_ns: now.saturating_add(exec_ns).saturating_add(slack),
            chunk_len: shape.rows as u32,
            action_dim: shape.dim as u32,
            exec_horizon: shape.exec as u32,
            stage: st.stage.into(),
            produced_by: produced_by.into(),
            purified,
            control_period_ns: meta.period_ns,
        };
        sink.command(&header, &self.bufs.work[..shape.len()]);
        self.counters.commands += 1;
        let fin = Finish {
            decision,
            would_have: decision,
            on: Some((meta.id, digest)),
            commanded: true,
            latched: false,
            reasons: 0,
        };
        self.finish(now, fin, sink);
    }

    /// In shadow mode the VLA's chunk is commanded unchanged as soon as it arrives.
    fn shadow_command(&mut self, now: u64, sink: &mut dyn Sink) {
        let slack = self.cfg.deadlines.valid_slack_ns;
        let Some(st) = self
            .step
            .as_mut()
            .filter(|s| s.shadow && !s.shadow_commanded)
        else {
            return;
        };
        let Some(meta) = st.pending.and_then(|p| p.chunk) else {
            return;
        };
        let Some(ctx) = self.store.context(meta.id.source, meta.id.episode) else {
            return;
        };
        let len = meta.shape.len();
        let dec = &ctx.decoding;
        if dec.action_dim as usize != meta.shape.dim
            || decode_chunk(
                &self.bufs.raw[..len],
                meta.shape.rows,
                dec,
                &mut self.bufs.work[..len],
            )
            .is_err()
        {
            return;
        }
        let mut common = Common::new(Source::Base, st.episode, st.step, 0);
        common.t_capture_ns = meta.t_capture_ns;
        common.t_publish_ns = now;
        let exec_ns = meta.period_ns.saturating_mul(meta.shape.exec as u64);
        let header = CommandHeader {
            common,
            chunk_digest: meta.digest,
            valid_until_ns: now.saturating_add(exec_ns).saturating_add(slack),
            chunk_len: meta.shape.rows as u32,
            action_dim: meta.shape.dim as u32,
            exec_horizon: meta.shape.exec as u32,
            stage: Stage::Check.into(),
            produced_by: Source::Base.into(),
            purified: 0,
            control_period_ns: meta.period_ns,
        };
        st.shadow_commanded = true;
        sink.command(&header, &self.bufs.work[..len]);
        self.counters.commands += 1;
    }

    /// A shadow step ends at its check with what the router would have done next.
    fn finish_shadow(
        &mut self,
        now: u64,
        j: Judgement,
        chunk: Option<ChunkMeta>,
        sink: &mut dyn Sink,
    ) {
        let escalation = match self.next_stage(Stage::Check) {
            Stage::Repeat => Decision::Repeat,
            Stage::Fallback => Decision::Fallback,
            Stage::Strong => Decision::Strong,
            _ => Decision::Refuse,
        };
        let would_have = match j.response() {
            Response::Approve => Decision::Approve,
            Response::Repair => match chunk.and_then(|m| self.repair_speed(&m)) {
                Some(_) => Decision::ApprovePurified,
                None => escalation,
            },
            Response::Alarm => {
                self.alert(
                    now,
                    AlertKind::WouldHaveStopped(LatchCause::SafeAlarm),
                    sink,
                );
                Decision::Refuse
            }
            Response::Refuse => {
                self.alert(
                    now,
                    AlertKind::WouldHaveStopped(LatchCause::Violation),
                    sink,
                );
                Decision::Refuse
            }
            Response::Escalate => escalation,
        };
        let Some(st) = self.step.as_mut() else {
            return;
        };
        close(st, StageOutcome::Resolved, now);
        let fin = Finish {
            decision: Decision::Approve,
            would_have,
            on: chunk.map(|m| (m.id, m.digest)),
            commanded: st.shadow_commanded,
            latched: false,
            reasons: 0,
        };
        self.finish(now, fin, sink);
    }

    pub(super) fn stage_out_of_time(&mut self, now: u64, sink: &mut dyn Sink) {
        let Some(st) = self.step.as_mut() else {
            return;
        };
        st.reasons |= Reason::DEADLINE_MISSED;
        match st.pending {
            Some(p) if p.chunk.is_some() || p.frame_reasons != 0 => {
                self.evaluate(now, Reason::DEADLINE_MISSED, true, sink);
            }
            _ => {
                st.pending = None;
                self.escalate(now, StageOutcome::TimedOut, sink);
            }
        }
    }

    /// The step ran out of time (or the next step began): a safe stop, not latched.
    pub(super) fn step_out_of_time(&mut self, now: u64, sink: &mut dyn Sink) {
        let Some(st) = self.step.as_mut() else {
            return;
        };
        self.counters.step_timeouts += 1;
        close(st, StageOutcome::TimedOut, now);
        st.reasons |= Reason::DEADLINE_MISSED;
        let (shadow, shadow_commanded) = (st.shadow, st.shadow_commanded);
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
            on: None,
            commanded,
            latched: false,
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
        sink: &mut dyn Sink,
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
            on: None,
            commanded,
            latched: true,
            reasons: cause.reasons(),
        };
        self.finish(now, fin, sink);
    }

    /// Emits the step's one decision and accounts its cost.
    fn finish(&mut self, now: u64, fin: Finish, sink: &mut dyn Sink) {
        let Some(st) = self.step.take() else {
            return;
        };
        let (verdict, triggered, reasons, violations, worst) = match st.first {
            Some(j) => (j.verdict, j.triggered, j.reasons, j.violations, j.worst),
            None => (Verdict::Uncertain, false, Reason::MISSING_INPUT, 0, None),
        };
        let purified = st.uses.iter().any(|u| u.reached)
            || st.shadow
                && !matches!(
                    fin.would_have,
                    Decision::Approve | Decision::ApprovePurified
                );
        let cost = self.cost.record(&StepSummary {
            episode: st.episode,
            step: st.step,
            triggered,
            flagged: verdict != Verdict::Safe,
            purified,
            check_ns: st.check_ns,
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
            latched: fin.latched,
            commanded: fin.commanded,
            trail: st.trail,
            cost,
        });
    }

    /// A step that arrives while the stop is latched: refused at once, nothing commanded.
    fn decide_latched(
        &mut self,
        now: u64,
        id: Identity,
        t_capture_ns: u64,
        digest: u64,
        cause: LatchCause,
        sink: &mut dyn Sink,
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
            latched: true,
            commanded: false,
            trail,
            cost: self.cost.peek(),
        });
    }
}
