//! An open attempt's progress: what runs once its inputs are in (d_t once p̂ and the motion
//! are, c_t once M_t, p̂ and the region are), what it still waits for (its robot state, its
//! context, the router's decision on the step before, which its SAFE score and lift window
//! follow), the decisions and deadlines that resume it, and its publication to the
//! [`ResultSink`]. Every path that ends an attempt goes through [`Monitor::publish`].

use ipc_schemas::*;

use super::{dist, MapView, Monitor, ResultSink, Timing};
use crate::clock::Clock;
use crate::kernels::decode::probe_distance;
use crate::sidecar::history::Choice;
use crate::sidecar::join::{Closed, Key};
use crate::sidecar::result::{finish, Ending};

impl<C: Clock> Monitor<C> {
    /// The router's decision for a step (one per step) tells the SAFE history which attempt
    /// it approved: the step's own attempt when it approved one of this source's chunks — at
    /// the check (`approve`, `approve_purified`), after a re-run (`repeat`, naming the re-run),
    /// or as the stronger model (`strong`, for a sidecar of that model) — and otherwise the
    /// step's last attempt of this source, if any (`fallback`, `refuse`, another source).
    /// The later attempts of the episode that waited for it are resumed.
    pub(super) fn decided(&mut self, h: &DecisionHeader, sink: &mut dyn ResultSink) {
        let own = h.common.source == self.source() as u32;
        let choice = match Decision::try_from(h.decision) {
            Ok(
                Decision::Approve | Decision::ApprovePurified | Decision::Repeat | Decision::Strong,
            ) if own => Choice::Base(h.common.attempt),
            _ => Choice::Other,
        };
        let (c, at) = (h.common, h.common.t_publish_ns);
        self.lifts.decided(c.episode, c.step, choice, at);
        self.history.decided(c.episode, c.step, choice, at);
        self.resume(|_, _, k| (k.episode, k.step) > (c.episode, c.step), sink);
    }

    /// Advances the open attempts `which` selects (by slot and key) in step order: the first
    /// step scored begins in the SAFE history and the lift window, so a later one waiting too
    /// then waits for that step's decision. In slot order, a later step could be scored first,
    /// from the state before the earlier, which is then a stray (an arrival that completes
    /// two steps at once — a context, a robot state, a decision — made the lift window depend
    /// on which slots the steps had).
    pub(super) fn resume(
        &mut self,
        which: impl Fn(&Self, usize, &Key) -> bool,
        sink: &mut dyn ResultSink,
    ) {
        let order = |k: &Key| (k.episode, k.step, k.attempt);
        let mut after = None;
        loop {
            let next = (0..self.join.capacity())
                .filter_map(|i| Some((self.join.key(i)?, i)))
                .filter(|(k, i)| which(self, *i, k) && after.is_none_or(|a| order(k) > a))
                .min_by_key(|(k, _)| order(k));
            let Some((k, i)) = next else {
                return;
            };
            after = Some(order(&k));
            self.advance(i, sink);
        }
    }

    /// The router's decisions stopped (its publisher left or died): attempts no longer wait
    /// for them; the SAFE history falls back, flagged (`features_fallback`).
    pub fn router_gone(&mut self, sink: &mut dyn ResultSink) {
        self.history.forget_router();
        self.lifts.forget_router();
        self.resume(|_, _, _| true, sink);
    }

    /// Finishes every attempt whose deadline has passed (with what it has); later attempts
    /// whose SAFE score waited behind one of them are resumed.
    pub fn poll(&mut self, sink: &mut dyn ResultSink) {
        let now = self.clock.now_ns();
        let mut expired = false;
        while let Some(i) = self.join.expired(now) {
            self.publish(i, Closed::Expired, sink);
            expired = true;
        }
        if expired {
            self.resume(|_, _, _| true, sink);
        }
    }

    /// Open attempts waiting for a `robot_state`, a `context` or the decision on the step
    /// before theirs (not yet judged for it).
    pub fn waiting(&self) -> usize {
        (0..self.join.capacity())
            .filter(|&i| self.join.key(i).is_some() && self.waits(i))
            .count()
    }

    /// Finishes every open attempt now (at exit).
    /// In step order, as [`Self::resume`] advances: each is judged with what it has, scoring
    /// its step in the history first.
    pub fn flush(&mut self, sink: &mut dyn ResultSink) {
        let order = |k: Key| (k.episode, k.step, k.attempt);
        while let Some((_, i)) = (0..self.join.capacity())
            .filter_map(|i| Some((order(self.join.key(i)?), i)))
            .min()
        {
            self.publish(i, Closed::Expired, sink);
        }
    }

    /// Runs whatever the attempt now has the inputs for, and finishes it when complete and
    /// not waiting for a robot state or context.
    pub(super) fn advance(&mut self, i: usize, sink: &mut dyn ResultSink) {
        self.progress(i, false);
        if self.join.complete(i) && !self.waits(i) {
            self.publish(i, Closed::Complete, sink);
        }
    }

    /// Runs whatever the attempt has the inputs for; `last`: no more inputs will come (its
    /// deadline), so what it still waits for is judged missing.
    pub(super) fn progress(&mut self, i: usize, last: bool) {
        self.try_safe(i, last);
        self.try_motion(i, last);
        let s = self.join.state_mut(i);
        if s.partial.distance.is_none() {
            s.partial.distance = match (s.partial.p_hat, s.motion) {
                // Holding the object: d_t is only reported (p̂ to the tool), never a trigger.
                (Some(p), Some((_, tool, true))) => Some((Phase::Transport, dist(p, tool))),
                (Some(p), Some((m, tool, false))) => match probe_distance(p, tool, &m) {
                    // Moving away from p̂: the nearest point of the motion ray is the tool
                    // itself. The spec's +∞ made every clean episode alarm once the tool
                    // jittered back near the target (a conformal threshold of +∞ on tiny);
                    // the distance to the tool still alarms when far, and the note stays.
                    (Phase::Approach, d) if d == f32::INFINITY => {
                        s.partial.reasons |= Reason::MOVING_AWAY;
                        Some((Phase::Approach, dist(p, tool)))
                    }
                    other => Some(other),
                },
                _ => None,
            };
        }
        if s.attention.ready() {
            let t0 = self.clock.now_ns();
            let built = match self.attender.as_mut() {
                Some(a) => a.map(&mut self.join.state_mut(i).attention).is_ok(),
                None => true,
            };
            if !built {
                self.fault(i, "attention", Reason::REJECTED_INPUT);
            }
            self.attention_time(i, t0);
        }
        if self.scorable(i) && (last || (self.side_ready(i) && !self.lift_awaits(i))) {
            let t0 = self.clock.now_ns();
            self.score(i);
            self.attention_time(i, t0);
        }
    }

    /// M_t and Ω's source are in (p̂, or target masks in the attempt's `context`: the
    /// attention monitor without a probe) and c_t was not tried yet.
    pub(super) fn scorable(&self, i: usize) -> bool {
        let s = self.join.state(i);
        let masked = || {
            self.contexts
                .at(s.common.episode, s.common.t_capture_ns)
                .is_some_and(|(_, masks)| !masks.is_empty())
        };
        !s.scored && s.attention.map().is_some() && (s.partial.p_hat.is_some() || masked())
    }

    /// Whether the attempt still waits for its robot state or context before it can be
    /// judged: a chunk whose motion needs them, or an M_t whose region needs them; or for the
    /// decision its SAFE score follows (`safe_pending`).
    pub(super) fn waits(&self, i: usize) -> bool {
        let s = self.join.state(i);
        (s.chunk_shape.is_some() && !s.moved) || s.safe_pending.is_some() || self.scorable(i)
    }

    /// Whether the attempt's lift median waits for the decision of the step before (a window
    /// of one lift is the step's own and waits for nothing).
    pub(super) fn lift_awaits(&self, i: usize) -> bool {
        let c = self.join.state(i).common;
        self.th.lift_window > 1 && self.lifts.awaits_decision(c.episode, c.step)
    }

    pub(super) fn publish(&mut self, i: usize, how: Closed, sink: &mut dyn ResultSink) {
        if self.join.key(i).is_none() {
            return;
        }
        if how != Closed::Complete {
            // Judged with what it has: what it waited for is missing now.
            self.progress(i, true);
        }
        let end = Ending {
            missing: self.join.missing(i),
            deadline: how != Closed::Complete,
        };
        let now = self.clock.now_ns();
        let s = self.join.state(i);
        self.result.common = s.common;
        finish(&s.partial, end, &self.th, &mut self.result);
        let t = Timing {
            opened_ns: self.join.opened_ns(i),
            last_arrival_ns: s.last_arrival_ns,
            finished_ns: now,
        };
        let map = match (s.attention.map(), self.models.attention) {
            (Some(map), Some(a)) => Some(MapView {
                layer: a.layer,
                head: a.head as u32,
                cameras: &s.attention.cameras[..s.attention.n_cameras],
                map,
            }),
            _ => None,
        };
        self.counters.result(&self.result, end);
        sink.result(&self.result, map, how, t);
        self.join.close(i, how);
    }
}
