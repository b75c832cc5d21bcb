//! The stages of one step: judging an attempt, and what follows from the judgement.
//!
//! Data flow: a step waits for one *pending* attempt at a time (see `arrival.rs`) and judges
//! it here as soon as its chunk and, when the attempt is monitored, its monitor result are
//! there, or when the stage's deadline passes with what arrived. A judgement either ends the
//! step (approve, purify, latch: see `ending.rs`) or moves it on — another re-run, the next
//! stage, or refusal. The control fallback is computed on the spot from the last judged
//! attempt.

use xxhash_rust::xxh3::xxh3_64_with_seed;

use ipc_schemas::{
    ActionDecoding, Common, Reason, RerunHeader, Source, Stage, StageOutcome, Validity, MAX_OBJECTS,
};

use super::check::{CheckReport, PolicyChecker};
use super::cost::REPEAT;
use super::decisions::LatchCause;
use super::machine::Router;
use super::purify::{repair, Repairs, Scene};
use super::step::{close, stage_index, ChunkMeta, Judged, Pending};
use super::store::{Identity, Store};
use super::transitions::Start;
use super::verdict::{judge, Evidence, Judgement, Response};
use super::CommandSink;
use crate::kernels::decode::decode_chunk;

/// What the fallback may use of an attempt's monitor result.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Usable {
    p_hat: Option<[f32; 3]>,
    monitored: bool,
    lift: Option<f32>,
}

/// The scene a chunk of `meta`'s episode executes in, from `start`.
pub(super) fn scene_for<'a>(
    store: &'a Store,
    checker: &'a PolicyChecker,
    meta: &ChunkMeta,
    start: Start,
) -> Result<Scene<'a>, u32> {
    let ctx = store
        .context(meta.id.source, meta.id.episode)
        .ok_or(Reason::MISSING_INPUT)?;
    let dec = &ctx.decoding;
    if !fits(dec, meta) {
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

/// Whether the decoding block describes chunks of `meta`'s shape and action space.
pub(super) fn fits(dec: &ActionDecoding, meta: &ChunkMeta) -> bool {
    dec.action_dim as usize == meta.shape.dim && dec.action_space == meta.action_space
}

impl Router {
    /// Decodes the chunk `meta` describes from `bufs.raw` into `bufs.work` with its source's
    /// decoding block for its episode. Err(reason): `missing_input` without a block,
    /// `rejected_input` when the block does not describe the chunk or a value decodes to
    /// ±∞ or NaN (a wide un-normalisation range can overflow in any dim, checked or not).
    pub(super) fn decode_into_work(&mut self, meta: &ChunkMeta) -> Result<(), u32> {
        let ctx = self
            .store
            .context(meta.id.source, meta.id.episode)
            .ok_or(Reason::MISSING_INPUT)?;
        let len = meta.shape.len();
        let dec = &ctx.decoding;
        let out = &mut self.bufs.work[..len];
        let decoded = fits(dec, meta)
            && decode_chunk(&self.bufs.raw[..len], meta.shape.rows, dec, out).is_ok()
            && out.iter().all(|v| v.is_finite());
        if decoded {
            Ok(())
        } else {
            Err(Reason::REJECTED_INPUT)
        }
    }

    /// Where a command approved now starts: the current robot state (the last, within
    /// tolerance of now) with the drift its age allows. None when the last state is stale.
    pub(super) fn start_now(&self, now: u64) -> Option<Start> {
        self.store.current_robot(now).map(|r| Start {
            drift: self.checker.drift(now.saturating_sub(r.t_ns)),
            ..r.start
        })
    }

    /// Reasons the observation a chunk answers cannot be acted on now: captured in the future
    /// (`rejected_input`), older than the cap (`deadline_missed`: the world it saw may have
    /// changed), or without a robot state at its capture (`missing_input`, docs/ARCHITECTURE.md).
    pub(super) fn observation_reasons(&self, now: u64, meta: &ChunkMeta) -> u32 {
        let d = &self.cfg.deadlines;
        let t = meta.t_capture_ns;
        let mut reasons = 0;
        if t > now.saturating_add(d.robot_state_tolerance_ns) {
            reasons |= Reason::REJECTED_INPUT;
        } else if now.saturating_sub(t) > d.max_observation_age_ns {
            reasons |= Reason::DEADLINE_MISSED;
        }
        if self.store.robot_at(t).is_none() {
            reasons |= Reason::MISSING_INPUT;
        }
        reasons
    }

    /// Decodes and checks the pending chunk into `bufs.work` from where the robot is now;
    /// (report, reasons, decoded).
    fn check_attempt(&mut self, now: u64, meta: &ChunkMeta) -> (Option<CheckReport>, u32, bool) {
        if let Err(r) = self.decode_into_work(meta) {
            return (None, r, false);
        }
        let len = meta.shape.len();
        let reasons = self.observation_reasons(now, meta);
        let Some(start) = self.start_now(now) else {
            return (None, reasons | Reason::MISSING_INPUT, true);
        };
        match scene_for(&self.store, &self.checker, meta, start) {
            Ok(scene) => {
                match scene.check(&self.bufs.work[..len], meta.shape, &mut self.bufs.trans) {
                    Ok(rep) => (Some(rep), reasons, true),
                    Err(_) => (None, reasons | Reason::REJECTED_INPUT, true),
                }
            }
            Err(r) => (None, reasons | r, true),
        }
    }

    /// Judges the pending attempt with what arrived; returns the judgement, whether the chunk
    /// decoded, and what the fallback may use of the result.
    fn assess(&mut self, now: u64, p: &Pending, extra: u32) -> (Judgement, bool, Usable) {
        let monitored = p.id.source == Source::Base || self.cfg.hierarchy.strong_monitored;
        let mut reasons = extra | p.frame_reasons | p.monitor_reasons;
        if self.step.as_ref().is_some_and(|s| s.alarm) {
            reasons |= Reason::SAFE_ALARM;
        }
        let mut monitor = None;
        if let (true, 0, Some(m)) = (
            monitored,
            p.monitor_reasons,
            self.store.monitor(p.id, p.not_before_ns),
        ) {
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
        if let Some(dead_since) = self.sidecar_dead_since {
            // Seen alive only by judging an attempt that began after its death: a result
            // buffered before it proves nothing about now.
            if monitor.is_some() && p.not_before_ns > dead_since {
                self.sidecar_dead_since = None;
            } else {
                reasons |= Reason::SIDECAR_DEAD;
            }
        }
        let (check, decoded) = match p.chunk {
            Some(meta) => {
                let (check, r, decoded) = self.check_attempt(now, &meta);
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
        let usable = Usable {
            p_hat: monitor
                .filter(|m| {
                    m.valid & Validity::DISTANCE != 0 && m.p_hat.iter().all(|v| v.is_finite())
                })
                .map(|m| m.p_hat),
            monitored: monitored && monitor.is_some(),
            lift: monitor
                .filter(|m| m.valid & Validity::ATTENTION != 0 && m.lift.is_finite())
                .map(|m| m.lift),
        };
        (judge(&evidence, &self.cfg.monitors), decoded, usable)
    }

    /// Slows the judged chunk in `bufs.work` down to the limits (the original stays in
    /// `bufs.last`); the `Purified` bits on success.
    pub(super) fn repair_speed(&mut self, now: u64, meta: &ChunkMeta) -> Option<u32> {
        let len = meta.shape.len();
        let start = self.start_now(now)?;
        let scene = scene_for(&self.store, &self.checker, meta, start).ok()?;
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

    pub(super) fn evaluate(
        &mut self,
        now: u64,
        extra: u32,
        timed_out: bool,
        sink: &mut dyn CommandSink,
    ) {
        let Some(p) = self.step.as_mut().and_then(|s| s.pending.take()) else {
            return;
        };
        let (j, decoded, usable) = self.assess(now, &p, extra);
        let Some(st) = self.step.as_mut() else {
            return;
        };
        if st.stage == Stage::Check {
            st.first = Some(j);
            st.check_ns = now.saturating_sub(st.started_ns);
        }
        let meta = p.chunk.filter(|_| decoded);
        if let Some(m) = meta {
            // Keep the judged chunk: the fallback starts from it, whatever this stage does
            // to `work`.
            let len = m.shape.len();
            self.bufs.last[..len].copy_from_slice(&self.bufs.work[..len]);
            st.last = Some(Judged {
                meta: m,
                judgement: j,
                p_hat: usable.p_hat,
                monitored: usable.monitored,
                lift: usable.lift,
            });
        }
        if st.shadow {
            return self.finish_shadow(now, j, p.chunk, sink);
        }
        match (j.response(), meta) {
            (Response::Approve, Some(m)) => return self.approve(now, m, m.id.source, 0, sink),
            (Response::Repair, Some(m)) => {
                if let Some(bits) = self.repair_speed(now, &m) {
                    return self.approve(now, m, m.id.source, bits, sink);
                }
            }
            (Response::Alarm, _) => return self.latch(now, LatchCause::SafeAlarm, sink),
            (Response::Refuse, _) => return self.latch(now, LatchCause::Violation, sink),
            _ => {}
        }
        let outcome = if timed_out {
            StageOutcome::TimedOut
        } else {
            StageOutcome::Escalated
        };
        self.after_failed(now, outcome, sink);
    }

    /// The attempt did not resolve its stage (or never came): in the repeat stage another
    /// re-run while re-runs remain — the step's own deadline, checked first on every input,
    /// bounds them — else the next stage, the current one ending with `outcome`.
    fn after_failed(&mut self, now: u64, outcome: StageOutcome, sink: &mut dyn CommandSink) {
        let Some(st) = self.step.as_ref() else {
            return;
        };
        if st.stage == Stage::Repeat && st.reruns < self.cfg.hierarchy.repeat_max {
            let next = st.reruns + 1;
            self.send_rerun(now, Source::Base, next, sink);
        } else {
            self.escalate(now, outcome, sink);
        }
    }

    /// The first enabled stage after `from`.
    pub(super) fn next_stage(&self, from: Stage) -> Stage {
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

    pub(super) fn escalate(&mut self, now: u64, outcome: StageOutcome, sink: &mut dyn CommandSink) {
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

    fn send_rerun(&mut self, now: u64, source: Source, attempt: u32, sink: &mut dyn CommandSink) {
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
            not_before_ns: now,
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

    pub(super) fn stage_out_of_time(&mut self, now: u64, sink: &mut dyn CommandSink) {
        let Some(st) = self.step.as_mut() else {
            return;
        };
        st.reasons |= Reason::DEADLINE_MISSED;
        match st.pending {
            Some(p) if p.chunk.is_some() || p.frame_reasons != 0 => {
                self.evaluate(now, Reason::DEADLINE_MISSED, true, sink);
            }
            _ => {
                // Nothing arrived: a lost re-run is asked for again like a failed one.
                st.pending = None;
                self.after_failed(now, StageOutcome::TimedOut, sink);
            }
        }
    }
}
