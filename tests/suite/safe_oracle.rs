//! The SAFE history of a recorded closed-loop run, recomputed without the sidecar: from the
//! log's `hidden` frames (pooled with the kernel, scored with the head on its own) and the real
//! router's `decision` frames, following docs/MONITORS.md §3 written out here — every attempt of a
//! step is scored from the state after the step before, and that state advances once per step, on
//! the base attempt the router approved (when its command came from elsewhere, the step's last
//! base attempt published before the decision; when the decision came after the next step was
//! scored — that step's result says so, `features_fallback` — the last base attempt published
//! before the next step's features). Each live `safe_score` must equal this bit for bit; a
//! sidecar that steps its head on every attempt fails (checked), as would one that ignored
//! the decisions.

use std::collections::BTreeMap;
use std::path::Path;

use ipc_schemas::*;
use vigil::heads::Backend;
use vigil::kernels::pool::mean_pool;
use vigil::logfile::codec::Codec;
use vigil::logfile::payload::assemble;
use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};
use vigil::sidecar::models::{Models, SafeHead};

type Attempt = (u64, u64, u32);

#[derive(Default)]
struct Logged {
    /// Pooled SAFE-layer features per base attempt, and when their frame was published.
    features: BTreeMap<Attempt, (Vec<f32>, u64)>,
    /// The router's final decision per (episode, step): the approved base attempt, or None;
    /// and when it was sent.
    decided: BTreeMap<(u64, u64), (Option<u32>, u64)>,
    /// Live base results: SAFE score bits and reasons.
    live: BTreeMap<Attempt, (u32, u32, u32)>,
}

struct Reader<'a> {
    codec: Codec,
    layer: u32,
    tokens: Option<[u32; 2]>,
    out: &'a mut Logged,
    payload: Vec<u8>,
}

impl Visitor for Reader<'_> {
    fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
        let Some(signal) = c.signal else {
            return Ok(());
        };
        if c.metadata.get("vigil.kind").map(String::as_str) != Some("frame")
            || !matches!(signal, Signal::Hidden | Signal::Decision | Signal::Monitor)
        {
            return Ok(());
        }
        let f = self
            .codec
            .decode_frame(signal, data)
            .map_err(|e| e.to_string())?;
        match signal {
            Signal::Hidden => {
                let h: HiddenHeader = bytemuck::pod_read_unaligned(&f.header);
                let cm = h.common;
                if h.layer != self.layer || cm.source != Source::Base as u32 {
                    return Ok(());
                }
                assemble(signal, &f.header, &f.tensors, &mut self.payload)
                    .map_err(|e| e.to_string())?;
                let (n, d) = (h.n_tokens as usize, h.dim as usize);
                let range = self.tokens.map_or(0..n, |[a, b]| a as usize..b as usize);
                let dtype = Dtype::try_from(h.dtype).map_err(|e| e.to_string())?;
                let mut out = vec![0f32; d];
                mean_pool(&self.payload, dtype, n, d, range, &mut out)
                    .map_err(|e| e.to_string())?;
                self.out
                    .features
                    .insert((cm.episode, cm.step, cm.attempt), (out, cm.t_publish_ns));
            }
            Signal::Decision => {
                let h: DecisionHeader = bytemuck::pod_read_unaligned(&f.header);
                let cm = h.common;
                let d = Decision::try_from(h.decision).map_err(|e| e.to_string())?;
                // One decision per step: it names the base attempt it approved, at the check or
                // after a re-run; any other ending commits the step's last base attempt.
                let approved = match d {
                    Decision::Approve | Decision::ApprovePurified | Decision::Repeat
                        if cm.source == Source::Base as u32 =>
                    {
                        Some(cm.attempt)
                    }
                    _ => None,
                };
                self.out
                    .decided
                    .insert((cm.episode, cm.step), (approved, cm.t_publish_ns));
            }
            _ => {
                let m: MonitorHeader = bytemuck::pod_read_unaligned(&f.header);
                let cm = m.common;
                if cm.source == Source::Base as u32 && m.valid & Validity::SAFE != 0 {
                    self.out.live.insert(
                        (cm.episode, cm.step, cm.attempt),
                        (m.safe_score.to_bits(), m.reasons, m.features_attempt),
                    );
                }
            }
        }
        Ok(())
    }
}

/// Recomputes every live SAFE score of `log` (recorded with `--tensors all`, tiny's heads in
/// `models`); the scores compared and the steps whose history advanced on an attempt other
/// than 0.
pub fn check(log: &Path, models: &Path) -> (usize, usize) {
    check_with(log, models, Rule::Decided)
}

/// Which attempt the recomputed history advances on.
#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Rule {
    /// docs/MONITORS.md §3: the approved base attempt, else the step's last base attempt.
    Decided,
    /// Every attempt in turn, each from the state the one before left (a sidecar that steps
    /// its head on every frame it scores): must disagree on a run with re-runs, or this test
    /// could not tell.
    Every,
}

/// [`check`] under `rule`; with [`Rule::Every`] the count of disagreements instead of a panic.
pub fn check_with(log: &Path, models: &Path, rule: Rule) -> (usize, usize) {
    let mut m =
        Models::load(models, &Backend::Tract, Source::Base, SafeHead::Lstm).expect("models");
    let (head, _) = m.safe.as_mut().expect("a SAFE head");
    let (layer, tokens) = (head.layer, head.tokens);
    let mut logged = Logged::default();
    let mut r = Reader {
        codec: Codec::new().expect("codec"),
        layer,
        tokens,
        out: &mut logged,
        payload: Vec::new(),
    };
    LogReader::open(log)
        .expect("open")
        .read(&mut r)
        .expect("read");
    let head = &mut head.head;
    let n = head.state_len();
    assert!(n > 0, "the LSTM carries state");
    let (mut compared, mut advanced_elsewhere) = (0, 0);
    let mut state = vec![0f32; n];
    let mut next: BTreeMap<u32, (Vec<f32>, u64)> = BTreeMap::new();
    let mut current: Option<(u64, u64)> = None;
    let steps: Vec<(u64, u64)> = {
        let mut s: Vec<_> = logged.features.keys().map(|k| (k.0, k.1)).collect();
        s.dedup();
        s
    };
    for (episode, step) in steps {
        let attempts = (episode, step, 0)..=(episode, step, u32::MAX);
        if current.map(|c| c.0) != Some(episode) {
            state.fill(0.0);
        } else if let Some(prev) = current {
            // The step's own results say whether the decision for the step before had come
            // when its features were scored (`features_fallback`: it had not).
            let fallback = logged
                .live
                .range(attempts.clone())
                .any(|(_, v)| v.1 & Reason::FEATURES_FALLBACK != 0);
            let first_at = logged
                .features
                .range(attempts.clone())
                .map(|(_, v)| v.1)
                .min()
                .unwrap_or(u64::MAX);
            // The last base attempt of the step before published before `t`.
            let last_by = |t: u64| {
                next.iter()
                    .filter(|(_, (_, at))| *at <= t)
                    .map(|(a, _)| *a)
                    .next_back()
            };
            let chosen = match (rule, fallback, logged.decided.get(&prev)) {
                (Rule::Every, _, _) => next.keys().next_back().copied(),
                // Without the decision: the last base attempt read before this step's features
                // (one service delivers in order: those published before them).
                (Rule::Decided, true, _) | (Rule::Decided, false, None) => last_by(first_at),
                (Rule::Decided, false, Some((Some(a), _))) => Some(*a),
                (Rule::Decided, false, Some((None, t))) => last_by(*t),
            };
            if let Some(a) = chosen.and_then(|a| next.get(&a).map(|s| (a, s))) {
                state.copy_from_slice(&a.1 .0);
                advanced_elsewhere += usize::from(a.0 != 0);
            }
        }
        next.clear();
        current = Some((episode, step));
        for (&(_, _, attempt), (features, published)) in logged.features.range(attempts) {
            head.set_state(&state).expect("state");
            let p = head.run(features).expect("run")[0];
            let mut after = vec![0f32; n];
            head.state_into(&mut after);
            if rule == Rule::Every {
                state.copy_from_slice(&after);
            }
            next.insert(attempt, (after, *published));
            let Some(&(bits, _, features_attempt)) = logged.live.get(&(episode, step, attempt))
            else {
                continue;
            };
            assert_eq!(features_attempt, attempt, "({episode}, {step}, {attempt})");
            if rule == Rule::Every {
                compared += usize::from(bits != p.to_bits());
                continue;
            }
            assert_eq!(
                bits,
                p.to_bits(),
                "({episode}, {step}, {attempt}): live {} recomputed {p}",
                f32::from_bits(bits)
            );
            compared += 1;
        }
    }
    (compared, advanced_elsewhere)
}
