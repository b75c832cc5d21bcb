//! How attempts arrive: a step opens on the base VLA's attempt 0; each later frame is filed
//! against the step's one pending attempt (same episode, step, attempt and source), or counted
//! and ignored. Validation happens here, so a rejected frame still closes its attempt with the
//! reason instead of leaving the step to wait for its deadline — unless it came on another
//! source's service (its identity is then a lie) — but only a valid frame begins a step.
//!
//! Data flow: `on_action` copies the chunk's raw values into the preallocated `bufs.raw` and
//! records its shape and digest; `on_monitor` files the result in the store; either then
//! tries to judge the pending attempt (`stages.rs`).

use ipc_schemas::hash::chunk_digest;
use ipc_schemas::validate::validate_action;
use ipc_schemas::{
    ActionHeader, CommandFlags, Dtype, Expect, MonitorHeader, Reason, Source, Stage,
};

use super::cost::StageUse;
use super::decisions::Trail;
use super::machine::Router;
use super::purify::Shape;
use super::step::{ChunkMeta, CommandSpec, EarlyEnd, Pending, StepState};
use super::store::Identity;
use super::verdict::raises_alarm;
use super::CommandSink;
use crate::kernels::convert::to_f32;

impl Router {
    fn pending_mut(&mut self, id: Identity) -> Option<&mut Pending> {
        self.step
            .as_mut()
            .and_then(|s| s.pending.as_mut())
            .filter(|p| p.id == id)
    }

    pub(super) fn on_action(
        &mut self,
        now: u64,
        service: Source,
        h: &ActionHeader,
        payload: &[u8],
        sink: &mut dyn CommandSink,
    ) {
        let Some(id) = Identity::of(&h.common) else {
            self.counters.rejected += 1;
            return;
        };
        let model_id = match service {
            Source::Base => self.expect.base_model_id,
            Source::Strong => self.expect.strong_model_id,
            Source::None => None,
        };
        let expect = Expect {
            source: Some(service),
            model_id,
        };
        let valid = match service {
            Source::None => Err(Reason::REJECTED_INPUT),
            _ => validate_action(h, payload, &self.limits, &expect).map_err(|e| e.reason()),
        };
        if valid.is_err() {
            self.counters.rejected += 1;
            // A frame on one source's service claiming another's identity speaks for nobody:
            // it may not close the attempt it names, let alone begin a step.
            if id.source != service {
                return;
            }
        }
        let digest = chunk_digest(&h.common, payload);
        let in_progress = self
            .step
            .as_ref()
            .is_some_and(|s| (s.episode, s.step) == (id.episode, id.step));
        if valid.is_ok() && id.source == Source::Base && id.attempt == 0 && !in_progress {
            // Only a valid first chunk begins a step (a rejected one would end the step in
            // progress for nothing), and only once per step of the started episode (see
            // `episodes.rs`).
            if !self.store.episodes.admits(id.episode, id.step) {
                self.counters.not_started += 1;
                return;
            }
            if self.step.is_some() {
                self.end_early(now, EarlyEnd::Superseded, sink);
            }
            self.store.episodes.begin(id.episode, id.step);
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
                let n = actions.len() / 4;
                let decoded = self
                    .bufs
                    .raw
                    .get_mut(..n)
                    .map(|raw| to_f32(actions, Dtype::F32, raw));
                if !matches!(decoded, Some(Ok(()))) {
                    // Validated against the limits the buffer was sized by: unreachable.
                    return;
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
        sink: &mut dyn CommandSink,
    ) {
        if rejected == 0 {
            self.store.put_monitor(h, now);
        }
        let Some(id) = Identity::of(&h.common) else {
            return;
        };
        if rejected == 0 && id.source == Source::Base {
            self.heard = Some((id.episode, id.step));
        }
        let alarm = rejected == 0 && raises_alarm(h);
        let step = self
            .step
            .as_mut()
            .filter(|s| alarm && (s.episode, s.step) == (id.episode, id.step));
        if let Some(st) = step {
            // Whichever attempt it judged, the step stops now.
            st.alarm = true;
            self.try_evaluate(now, sink);
        } else if let Some(p) = self.pending_mut(id) {
            p.monitor_reasons |= rejected;
            self.try_evaluate(now, sink);
        }
    }

    pub(super) fn start_step(&mut self, now: u64, id: Identity, t_capture_ns: u64, digest: u64) {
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
                not_before_ns: t_capture_ns,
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
            forward_ns: now.saturating_sub(t_capture_ns),
            reasons: 0,
            alarm: self.store.alarm_for(id.episode, id.step),
        });
    }

    /// Judges the pending attempt once everything it waits for is there, or at once when the
    /// step's SAFE alarm was raised (nothing that is still to come could change that).
    fn try_evaluate(&mut self, now: u64, sink: &mut dyn CommandSink) {
        let Some(st) = self.step.as_ref() else {
            return;
        };
        let Some(p) = st.pending.as_ref() else {
            return;
        };
        let monitored = p.id.source == Source::Base || self.cfg.hierarchy.strong_monitored;
        let arrived = p.frame_reasons != 0
            || p.chunk.is_some()
                && (!monitored
                    || p.monitor_reasons != 0
                    || self.store.monitor(p.id, p.not_before_ns).is_some());
        if st.alarm || arrived {
            self.evaluate(now, 0, false, sink);
        }
    }

    /// In shadow mode the VLA's chunk is commanded unchanged as soon as it arrives.
    fn shadow_command(&mut self, now: u64, sink: &mut dyn CommandSink) {
        let meta = self
            .step
            .as_ref()
            .filter(|s| s.shadow && !s.shadow_commanded)
            .and_then(|s| s.pending)
            .and_then(|p| p.chunk);
        let Some(meta) = meta else {
            return;
        };
        let valid_until_ns = self.valid_until(now, &meta);
        if self.decode_into_work(&meta).is_err() {
            return;
        }
        let len = meta.shape.len();
        let spec = CommandSpec {
            flags: CommandFlags::SHADOW,
            ..CommandSpec::of(&meta, Source::Base, Stage::Check, valid_until_ns)
        };
        let header = spec.header(now);
        if let Some(st) = self.step.as_mut() {
            st.shadow_commanded = true;
        }
        sink.command(&header, &self.bufs.work[..len]);
        self.counters.commands += 1;
    }
}
