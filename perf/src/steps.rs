//! Per-step latencies read back from a vigil log, from the publish times the frames carry (one
//! CLOCK_MONOTONIC on one machine), so they are measured outside the processes that did the
//! work and cross-check those processes' own stage histograms. For each base-model step:
//! - **critical path**: its last VLA input of attempt 0 published → the sidecar's result for
//!   attempt 0 published (what the router waits for);
//! - **decision path**: that result published → the step's first command published, for steps
//!   the check stage approved at once (the router's own work and one hop);
//! - **whole step**: the first VLA input of attempt 0 published → the step's first command
//!   published, for every step with a command (escalated ones included, so its tail is the
//!   hierarchy's).
//!
//! Also counted: steps whose decision named a missed deadline or a dead sidecar.
//!
//! Each is kept raw and corrected for coordinated omission against the control period
//! (hdrhistogram's `record_correct`: a value above the period also stands for the steps it held
//! up).

use std::collections::BTreeMap;
use std::path::Path;

use hdrhistogram::Histogram;
use ipc_schemas::{CommandHeader, Common, DecisionHeader, Reason, Signal, Source, Stage};
use vigil::logfile::codec::Codec;
use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};

/// A latency histogram in ns (1 ns – 60 s, 3 significant digits).
pub fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("constant histogram bounds")
}

/// p50 / p99 / p99.9 / max in µs, and the count, as JSON.
pub fn quantiles(h: &Histogram<u64>) -> serde_json::Value {
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
    serde_json::json!({"count": h.len(), "p50_us": us(0.5), "p99_us": us(0.99),
        "p999_us": us(0.999), "max_us": h.max() as f64 / 1e3})
}

#[derive(Default, Clone, Copy)]
struct Times {
    first_input: Option<u64>,
    last_input: Option<u64>,
    monitor: Option<u64>,
    /// The first command's publish time and whether the check stage produced it.
    command: Option<(u64, bool)>,
    /// A decision of the step named a missed deadline or a dead sidecar.
    late: bool,
}

#[derive(Default)]
struct Collect {
    codec: Option<Codec>,
    steps: BTreeMap<(u64, u64), Times>,
    undecodable: u64,
}

impl Visitor for Collect {
    fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
        let Some(signal) = c.signal else {
            return Ok(());
        };
        let input = matches!(
            signal,
            Signal::Hidden | Signal::KVis | Signal::QAct | Signal::Action
        );
        if !(input || matches!(signal, Signal::Monitor | Signal::Command | Signal::Decision)) {
            return Ok(());
        }
        let codec = self.codec.as_ref().ok_or("no codec")?;
        let header = match codec.decode_frame_header(signal, data) {
            Ok(h) if h.len() >= size_of::<Common>() => h,
            _ => {
                self.undecodable += 1;
                return Ok(());
            }
        };
        let common: Common = bytemuck::pod_read_unaligned(&header[..size_of::<Common>()]);
        let t = common.t_publish_ns;
        let base = common.source == Source::Base as u32;
        let at = self.steps.entry((common.episode, common.step)).or_default();
        match signal {
            Signal::Command => {
                if at.command.is_none() {
                    let at_once = bytemuck::try_pod_read_unaligned::<CommandHeader>(&header)
                        .is_ok_and(|h| {
                            h.stage == Stage::Check as u32
                                && h.common.attempt == 0
                                && h.produced_by == Source::Base as u32
                        });
                    at.command = Some((t, at_once));
                }
            }
            Signal::Decision => {
                let late = Reason::DEADLINE_MISSED | Reason::SIDECAR_DEAD;
                at.late |= bytemuck::try_pod_read_unaligned::<DecisionHeader>(&header)
                    .is_ok_and(|h| h.reasons & late != 0);
            }
            _ if !base || common.attempt != 0 => {}
            Signal::Monitor => at.monitor = at.monitor.or(Some(t)),
            _ => {
                at.first_input = Some(at.first_input.map_or(t, |f| f.min(t)));
                at.last_input = Some(at.last_input.map_or(t, |l| l.max(t)));
            }
        }
        Ok(())
    }
}

/// One path's histograms, raw and corrected for coordinated omission.
pub struct PathLatency {
    pub raw: Histogram<u64>,
    pub corrected: Histogram<u64>,
}

impl PathLatency {
    fn new() -> Self {
        PathLatency {
            raw: histogram(),
            corrected: histogram(),
        }
    }

    fn record(&mut self, from: Option<u64>, to: Option<u64>, period_ns: u64) {
        if let (Some(a), Some(b)) = (from, to) {
            let v = b.saturating_sub(a).max(1);
            self.raw.saturating_record(v);
            // Only fails for a value beyond the histogram's range, already clamped above.
            let _ = self
                .corrected
                .record_correct(v.min(self.corrected.high()), period_ns);
        }
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({"raw": quantiles(&self.raw), "corrected": quantiles(&self.corrected)})
    }
}

/// What a log says about its steps' latencies.
pub struct StepLatencies {
    pub critical: PathLatency,
    pub decision: PathLatency,
    pub whole: PathLatency,
    /// Steps with a VLA input; with a result for attempt 0; with a command; approved at once.
    pub steps: u64,
    pub judged: u64,
    pub commanded: u64,
    pub approved_at_once: u64,
    /// Steps a decision called late (a missed deadline or a dead sidecar).
    pub late: u64,
    /// Steps without a command other than the run's last (whose command can be cut off by the
    /// shutdown: the operator's stop, then SIGTERM).
    pub uncommanded_before_end: u64,
    pub undecodable: u64,
    /// The first input's and the last command's publish times: the run's span.
    pub span: Option<(u64, u64)>,
}

impl StepLatencies {
    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "steps": self.steps, "judged": self.judged, "commanded": self.commanded,
            "approved_at_once": self.approved_at_once, "late": self.late,
            "uncommanded_before_end": self.uncommanded_before_end,
            "undecodable": self.undecodable,
            "critical_path": self.critical.json(), "decision_path": self.decision.json(),
            "whole_step": self.whole.json(),
        })
    }
}

/// Reads `log` and measures its steps against the control period `period_ns`.
pub fn read(log: &Path, period_ns: u64) -> Result<StepLatencies, String> {
    let mut c = Collect {
        codec: Some(Codec::new().map_err(|e| e.to_string())?),
        ..Default::default()
    };
    let mut reader = LogReader::open(log).map_err(|e| format!("{}: {e}", log.display()))?;
    reader
        .read(&mut c)
        .map_err(|e| format!("{}: {e}", log.display()))?;
    let mut out = StepLatencies {
        critical: PathLatency::new(),
        decision: PathLatency::new(),
        whole: PathLatency::new(),
        steps: 0,
        judged: 0,
        commanded: 0,
        approved_at_once: 0,
        late: 0,
        uncommanded_before_end: 0,
        undecodable: c.undecodable,
        span: None,
    };
    let last = c.steps.values().filter_map(|t| t.first_input).max();
    for t in c.steps.values().filter(|t| t.first_input.is_some()) {
        out.uncommanded_before_end += u64::from(t.command.is_none() && t.first_input != last);
        out.steps += 1;
        let (a, b) = (
            t.first_input.unwrap_or(0),
            t.command.map_or(t.last_input.unwrap_or(0), |c| c.0),
        );
        out.span = Some(out.span.map_or((a, b), |(x, y)| (x.min(a), y.max(b))));
        out.judged += u64::from(t.monitor.is_some());
        out.commanded += u64::from(t.command.is_some());
        out.late += u64::from(t.late);
        out.critical.record(t.last_input, t.monitor, period_ns);
        out.whole
            .record(t.first_input, t.command.map(|c| c.0), period_ns);
        if let Some((cmd, true)) = t.command {
            out.approved_at_once += 1;
            out.decision.record(t.monitor, Some(cmd), period_ns);
        }
    }
    Ok(out)
}
