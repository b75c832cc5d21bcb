//! `hidden` arrival: pooled over the heads' token range (or taken as the VLA pooled it, when
//! the range agrees), fed to the probe (p̂) and kept for the SAFE head — scored from the state
//! the history gives for the step once it can give it (the router's decision for the step
//! before has come), its next state kept for the history to commit if the router approves this
//! attempt.

use ipc_schemas::validate::validate_hidden;
use ipc_schemas::{Dtype, HiddenHeader, Reason};

use super::{part, Monitor, ResultSink};
use crate::clock::Clock;
use crate::kernels::convert::to_f32;
use crate::kernels::pool::mean_pool;
use crate::sidecar::history::Settled;
use crate::sidecar::models::Accumulate;

impl<C: Clock> Monitor<C> {
    pub(super) fn hidden(&mut self, h: &HiddenHeader, payload: &[u8], sink: &mut dyn ResultSink) {
        let probe = self.models.probe.as_ref().filter(|m| m.layer == h.layer);
        let safe = self
            .models
            .safe
            .as_ref()
            .filter(|(m, _)| m.layer == h.layer);
        let (want_id, part) = match (probe, safe) {
            (Some(p), _) => (p.model_id, part::PROBE),
            (None, Some((s, _))) => (s.model_id, part::SAFE),
            (None, None) => {
                self.counters.unused += 1;
                return;
            }
        };
        let (run_probe, run_safe) = (probe.is_some(), safe.is_some());
        let Some(i) = self.slot(&h.common, part, sink) else {
            return;
        };
        let t0 = self.clock.now_ns();
        let dtype = match validate_hidden(h, payload, &self.settings.limits, &self.expect(want_id))
        {
            Ok(d) => d,
            Err(e) => return self.rejected_then(i, &e, sink),
        };
        if run_probe {
            self.run_probe(i, h, payload, dtype);
        }
        let t1 = self.clock.now_ns();
        if run_safe {
            self.run_safe(i, h, payload, dtype);
        }
        let t2 = self.clock.now_ns();
        let p = &mut self.join.state_mut(i).partial;
        p.compute_ns[0] += t1 - t0;
        p.compute_ns[2] += t2 - t1;
        p.compute_ns[3] += t2 - t0;
        self.advance(i, sink);
    }

    /// Pools `h`'s payload over `tokens` (None: every token) into `self.pooled`; the dim.
    fn pool(
        &mut self,
        h: &HiddenHeader,
        payload: &[u8],
        dtype: Dtype,
        tokens: Option<[u32; 2]>,
    ) -> Result<usize, &'static str> {
        let (n, d) = (h.n_tokens as usize, h.dim as usize);
        let out = self.pooled.get_mut(..d).ok_or("above_limit")?;
        if h.pooled == 1 {
            // Pooled on the VLA side: only over the range the head was trained on.
            let r = h.pooled_range;
            let ok = match tokens {
                Some([a, b]) => (r.start, r.end) == (a, b),
                None => {
                    let all = h.visual.end.max(h.text.end).max(h.action.end);
                    r.start == 0 && r.end >= all
                }
            };
            if !ok {
                return Err("pooled_range");
            }
            to_f32(payload, dtype, out).map_err(|_| "pool")?;
        } else {
            let range = tokens.map_or(0..n, |[a, b]| a as usize..b as usize);
            mean_pool(payload, dtype, n, d, range, out).map_err(|_| "pool")?;
        }
        Ok(d)
    }

    fn run_probe(&mut self, i: usize, h: &HiddenHeader, payload: &[u8], dtype: Dtype) {
        let tokens = self.models.probe.as_ref().and_then(|m| m.tokens);
        let d = match self.pool(h, payload, dtype, tokens) {
            Ok(d) => d,
            Err(kind) => return self.fault(i, kind, Reason::REJECTED_INPUT),
        };
        let Some(m) = self.models.probe.as_mut() else {
            return;
        };
        let p_hat = match m.head.run(&self.pooled[..d]) {
            Ok([x, y, z, ..]) => [*x, *y, *z],
            _ => return self.fault(i, "probe", Reason::REJECTED_INPUT),
        };
        if !p_hat.iter().all(|v| v.is_finite()) {
            return self.fault(i, "probe_not_finite", Reason::REJECTED_INPUT);
        }
        self.join.state_mut(i).partial.p_hat = Some(p_hat);
    }

    /// Pools the SAFE head's features into the attempt's slot; [`Monitor::try_safe`] scores
    /// them.
    fn run_safe(&mut self, i: usize, h: &HiddenHeader, payload: &[u8], dtype: Dtype) {
        // One pooling serves both heads when they read the same layer and tokens.
        let shares = match (&self.models.probe, &self.models.safe) {
            (Some(p), Some((s, _))) => p.layer == s.layer && p.tokens == s.tokens,
            _ => false,
        };
        let tokens = self.models.safe.as_ref().and_then(|(m, _)| m.tokens);
        let d = if shares && self.join.state(i).partial.p_hat.is_some() {
            h.dim as usize
        } else {
            match self.pool(h, payload, dtype, tokens) {
                Ok(d) => d,
                Err(kind) => return self.fault(i, kind, Reason::REJECTED_INPUT),
            }
        };
        let s = self.join.state_mut(i);
        let Some(kept) = s.safe_features.get_mut(..d) else {
            return self.fault(i, "above_limit", Reason::REJECTED_INPUT);
        };
        kept.copy_from_slice(&self.pooled[..d]);
        s.safe_pending = Some((d, h.common.t_publish_ns));
    }

    /// Whether an open attempt of an earlier step still waits for its SAFE score: the history
    /// advances in step order, so this one waits behind it.
    fn safe_behind(&self, i: usize) -> bool {
        let at = |j: usize| self.join.key(j).map(|k| (k.episode, k.step));
        let mine = at(i);
        (0..self.join.capacity()).any(|j| {
            j != i && at(j) < mine && at(j).is_some() && self.join.state(j).safe_pending.is_some()
        })
    }

    /// Scores attempt `i`'s kept SAFE features from the state the history gives for its step,
    /// and keeps the state they lead to for the history to commit if the router approves this
    /// attempt — once the history can say which state that is: while the router has not yet
    /// decided the step before, the score waits for its decision, unless `last` (the
    /// attempt's deadline: the step before is then settled without it, and the result says so).
    pub(super) fn try_safe(&mut self, i: usize, last: bool) {
        let s = self.join.state(i);
        let Some((d, published)) = s.safe_pending else {
            return;
        };
        let c = s.common;
        if !last && (self.history.awaits_decision(c.episode, c.step) || self.safe_behind(i)) {
            return;
        }
        let t0 = self.clock.now_ns();
        let Some((m, acc)) = self.models.safe.as_mut() else {
            return;
        };
        let n = m.head.state_len();
        let (state, settled) = self.history.begin(c.episode, c.step);
        let (sum, latched) = (state[n], state[n + 1] != 0.0);
        let scored = m.head.set_state(&state[..n]).and_then(|()| {
            m.head
                .run(&s.safe_features[..d])
                .map(|o| o.first().copied())
        });
        self.join.state_mut(i).safe_pending = None;
        let p_fail = match scored {
            Ok(Some(p)) if p.is_finite() => p,
            _ => return self.fault(i, "safe", Reason::REJECTED_INPUT),
        };
        let score = match acc {
            Accumulate::Stream => p_fail,
            Accumulate::Sum => sum + p_fail,
        };
        m.head.state_into(&mut self.next_state[..n]);
        self.next_state[n] = score;
        self.next_state[n + 1] = f32::from(u8::from(latched || score > self.th.safe_limit(c.step)));
        // The attempt is the monitored source's (the identity check said so).
        self.history
            .record(c.episode, c.step, c.attempt, published, &self.next_state);
        let dt = self.clock.now_ns() - t0;
        let p = &mut self.join.state_mut(i).partial;
        p.safe = Some((score, latched));
        if settled != Settled::Decided {
            p.reasons |= Reason::FEATURES_FALLBACK;
        }
        p.compute_ns[2] += dt;
        p.compute_ns[3] += dt;
    }
}
