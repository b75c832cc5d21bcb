//! The sidecar's lanes and what feeds them. A [`Lane`] is one source's [`Monitor`] with its
//! output ports (`monitor`, `attention_map`) and stage latencies. [`Dispatch`] routes each
//! received frame: a source's own frames to its lane, `robot_state` and `decision` to every
//! lane, and frames of a source that has no models to a count (reported once, never scored).
//! Also the lane's `stats` header and HdrHistogram interval log.

use ipc_schemas::*;
use serde_json::json;
use vigil::clock::{monotonic_ns, MonotonicClock};
use vigil::diag::Level;
use vigil::ipc::ports::SignalPublisher;
use vigil::latency::Latency;
use vigil::sidecar::join::Closed;
use vigil::sidecar::monitor::{MapView, Monitor, ResultSink, Timing};

use crate::cmd::emit_live;

/// Where an input's frames go.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Route {
    /// To lane `n`.
    Lane(usize),
    /// To every lane (robot-wide signals).
    All,
    /// A source without models: counted.
    Unmodelled(Source),
}

/// One source's monitor and its outputs.
pub(super) struct Lane {
    pub source: Source,
    pub monitor: Monitor<MonotonicClock>,
    pub out: Out,
    /// Each fault kind's count when it was last logged.
    pub logged: Vec<(&'static str, u64)>,
}

impl Lane {
    /// Logs each fault kind with its reason: the first time (also as a `fault` event) and
    /// whenever its count has doubled since, so a steady fault does not flood stderr.
    pub(super) fn log_faults(&mut self) {
        for (kind, count, note) in self.monitor.counters.faults.notes() {
            let at = match self.logged.iter().position(|l| l.0 == kind) {
                Some(at) => at,
                None => {
                    self.logged.push((kind, 0));
                    self.logged.len() - 1
                }
            };
            let last = self.logged[at].1;
            if count == last || (last > 0 && count < 2 * last) {
                continue;
            }
            self.logged[at].1 = count;
            vigil::diag!(
                Level::Warn,
                "vigil-sidecar",
                "{} lane: {kind} ({count} so far): {note}",
                self.source.as_str()
            );
            if last == 0 {
                emit_live(&json!({
                    "event": "fault",
                    "source": self.source.as_str(),
                    "kind": kind,
                    "text": note.to_string(),
                }));
            }
        }
    }
}

/// Every lane, and the frames of sources without one.
pub(super) struct Dispatch {
    pub lanes: Vec<Lane>,
    /// Frames of sources without models, by source code.
    pub unmodelled: [u64; 3],
}

impl Dispatch {
    pub(super) fn frame(
        &mut self,
        route: Route,
        signal: Signal,
        service: &str,
        h: &[u8],
        p: &[u8],
    ) {
        match route {
            Route::Lane(l) => {
                if let Some(lane) = self.lanes.get_mut(l) {
                    lane.monitor.raw_frame(signal, h, p, &mut lane.out);
                }
            }
            Route::All => {
                for lane in &mut self.lanes {
                    lane.monitor.raw_frame(signal, h, p, &mut lane.out);
                }
            }
            Route::Unmodelled(s) => {
                let n = &mut self.unmodelled[s as usize % 3];
                if *n == 0 {
                    vigil::diag!(
                        Level::Warn,
                        "vigil-sidecar",
                        "frames of source {} arrive on {service} and no models were given for it: they are counted, not scored",
                        s.as_str()
                    );
                    emit_live(
                        &json!({"event": "source_unmodelled", "source": s.as_str(), "service": service}),
                    );
                }
                *n += 1;
            }
        }
    }

    /// A refused publisher's frame, counted by the lanes it would have reached.
    pub(super) fn refused(&mut self, route: Route) {
        for (i, lane) in self.lanes.iter_mut().enumerate() {
            if route == Route::All || route == Route::Lane(i) {
                lane.monitor.counters.reject("untrusted_publisher");
            }
        }
    }

    /// The earliest deadline of any lane's open attempts.
    pub fn next_deadline(&self) -> Option<u64> {
        self.lanes
            .iter()
            .filter_map(|l| l.monitor.next_deadline())
            .min()
    }

    /// Whether an open attempt waits for its robot state, context or the decision before it.
    pub fn awaiting(&self) -> bool {
        self.lanes.iter().any(|l| l.monitor.waiting() > 0)
    }

    /// The router's decisions stopped: no attempt waits for them any more.
    pub fn router_gone(&mut self) {
        for l in &mut self.lanes {
            l.monitor.router_gone(&mut l.out);
        }
    }

    /// Publishes every attempt whose deadline passed.
    pub fn poll(&mut self) {
        for l in &mut self.lanes {
            l.monitor.poll(&mut l.out);
        }
    }

    /// Publishes every open attempt (at exit).
    pub fn flush(&mut self) {
        for l in &mut self.lanes {
            l.monitor.flush(&mut l.out);
        }
    }
}

/// Publishes results and keeps the latencies.
pub(super) struct Out {
    pub monitor: SignalPublisher<MonitorHeader>,
    pub map: SignalPublisher<AttentionMapHeader>,
    pub latency: Latency,
    pub send_errors: u64,
    pub published: u64,
}

impl ResultSink for Out {
    fn result(&mut self, r: &MonitorHeader, map: Option<MapView<'_>>, _: Closed, t: Timing) {
        let mut h = *r;
        h.common.t_publish_ns = monotonic_ns();
        if let Err(e) = self.monitor.publish(&h, &[]) {
            self.send_error(&e);
        } else {
            self.published += 1;
        }
        let published = monotonic_ns();
        self.latency
            .record(t.opened_ns, t.last_arrival_ns, published, r.compute_ns);
        if let Some(m) = map {
            self.send_map(&h.common, m);
        }
    }
}

impl Out {
    pub(super) fn send_error(&mut self, e: &dyn std::fmt::Display) {
        self.send_errors += 1;
        if self.send_errors <= 10 || self.send_errors.is_power_of_two() {
            vigil::diag!(
                Level::Warn,
                "vigil-sidecar",
                "cannot publish: {e} ({} so far)",
                self.send_errors
            );
        }
    }

    fn send_map(&mut self, common: &Common, m: MapView<'_>) {
        let mut h = AttentionMapHeader {
            common: *common,
            layer: m.layer,
            head: m.head,
            n_cameras: m.cameras.len() as u32,
            ..Default::default()
        };
        // The grids in table order, contiguous (as the contract wants), from the K block.
        let mut len = 0usize;
        for (c, t) in h.cameras.iter_mut().zip(m.cameras) {
            let cells = (t.grid_rows * t.grid_cols) as usize;
            *c = MapCamera {
                camera_index: t.camera_index,
                rows: t.grid_rows,
                cols: t.grid_cols,
                reserved: 0,
                offset: (len * 4) as u64,
                bytes: (cells * 4) as u64,
            };
            len += cells;
        }
        let cameras = m.cameras;
        let sent = self.map.publish_with(&h, len * 4, |buf| {
            let mut at = 0;
            for t in cameras {
                let (first, cells) = (t.first_vis as usize, (t.grid_rows * t.grid_cols) as usize);
                for v in m.map.get(first..first + cells).unwrap_or(&[]) {
                    buf[at..at + 4].copy_from_slice(&v.to_le_bytes());
                    at += 4;
                }
            }
        });
        if let Err(e) = sent {
            self.send_error(&e);
        }
    }
}

pub(super) fn stats_header(
    lane: &Lane,
    n_histograms: u32,
    start: u64,
    end: u64,
    receive_errors: u64,
) -> StatsHeader {
    let mut h = StatsHeader {
        common: Common::new(lane.source, 0, 0, 0),
        process: ProcessKind::Sidecar.into(),
        n_histograms,
        interval_start_ns: start,
        interval_end_ns: end,
        ..Default::default()
    };
    (h.common.t_capture_ns, h.common.t_publish_ns) = (end, end);
    let (c, j, out) = (
        lane.monitor.counters,
        lane.monitor.join_counters(),
        &lane.out,
    );
    for (counter, value) in [
        (Counter::FramesIn, c.frames),
        (Counter::FramesOut, out.published),
        (Counter::Rejected, c.faults.total()),
        (Counter::Dropped, j.evicted + j.late + j.duplicates),
        (Counter::MissingInput, c.missing_input),
        (Counter::DeadlineMissed, c.deadline_missed),
        (Counter::Triggers, c.triggered),
        (Counter::LoanFailed, out.send_errors),
        (Counter::ReceiveErrors, receive_errors),
        (Counter::StepsMissed, j.holes),
    ] {
        h.counters[counter as usize] = value;
    }
    h
}

pub(super) use vigil::latency::IntervalLog;
