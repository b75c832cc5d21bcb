//! Latency stages in HdrHistogram form, for the processes' `stats` frames and summaries.
//! The sidecar's stages ([`SIDECAR_STAGES`]), for every published result: how long its
//! frames took to join (first frame → last part), the critical path (last part → result
//! published: what the router waits for), each monitor's compute time, and the whole (first
//! frame → published). The router's ([`ROUTER_STAGES`]), for every command: the decision path
//! (the judging result's arrival → command published), the whole step (its first input's
//! arrival → command) and the observation's age (capture → command). Histograms are
//! preallocated (1 ns – 60 s, 3 significant digits), so recording never allocates; once per
//! stats period the interval's histograms are serialized into a `stats` payload (records of
//! stage id, length, HdrHistogram V2), added to the run's totals and reset.

use hdrhistogram::serialization::{Serializer, V2Serializer};
use hdrhistogram::Histogram;

/// A process's stages: ids as `stats` frames carry them, with the names logs and summaries
/// use. Ids are unique across processes.
pub type Stages<const N: usize> = [(u32, &'static str); N];

/// The sidecar's stages.
pub const SIDECAR_STAGES: Stages<6> = [
    (1, "join"),
    (2, "critical_path"),
    (3, "probe"),
    (4, "attention"),
    (5, "safe"),
    (6, "total"),
];

/// The router's stages.
pub const ROUTER_STAGES: Stages<3> = [(11, "decision"), (12, "step"), (13, "capture_to_command")];

/// Latest value a histogram keeps exactly (larger ones are clamped to it).
const MAX_NS: u64 = 60_000_000_000;

fn histogram() -> Histogram<u64> {
    // Constant bounds (1 ≤ low, high ≥ 2·low, 3 digits): valid by construction.
    Histogram::new_with_bounds(1, MAX_NS, 3).expect("constant histogram bounds")
}

/// Per-stage histograms of the current interval and of the whole run.
pub struct Latency<const N: usize = 6> {
    stages: &'static Stages<N>,
    interval: [Histogram<u64>; N],
    total: [Histogram<u64>; N],
    serializer: V2Serializer,
    /// A serialized histogram, reused.
    bytes: Vec<u8>,
}

impl Default for Latency<6> {
    fn default() -> Self {
        Latency::new(&SIDECAR_STAGES)
    }
}

impl<const N: usize> Latency<N> {
    pub fn new(stages: &'static Stages<N>) -> Self {
        Latency {
            stages,
            interval: std::array::from_fn(|_| histogram()),
            total: std::array::from_fn(|_| histogram()),
            serializer: V2Serializer::new(),
            bytes: Vec::with_capacity(4096),
        }
    }

    /// The stage table.
    pub fn stages(&self) -> &'static Stages<N> {
        self.stages
    }

    /// Records one value of stage `i` (index into the stage table).
    pub fn record_stage(&mut self, i: usize, ns: u64) {
        if let Some(h) = self.interval.get_mut(i) {
            h.saturating_record(ns.clamp(1, MAX_NS));
        }
    }

    /// The interval's histogram of stage `i` (index into the stage table).
    pub fn interval(&self, i: usize) -> Option<&Histogram<u64>> {
        self.interval.get(i)
    }

    /// The run's histogram of stage `i` (intervals ended so far).
    pub fn total(&self, i: usize) -> Option<&Histogram<u64>> {
        self.total.get(i)
    }

    /// Appends the interval's non-empty histograms to `out` as `stats` records; their count.
    pub fn stats_payload(&mut self, out: &mut Vec<u8>) -> u32 {
        let mut n = 0;
        for ((id, _), h) in self.stages.iter().zip(&self.interval) {
            if h.is_empty() {
                continue;
            }
            self.bytes.clear();
            if self.serializer.serialize(h, &mut self.bytes).is_err() {
                continue;
            }
            out.extend_from_slice(&id.to_le_bytes());
            out.extend_from_slice(&(self.bytes.len() as u32).to_le_bytes());
            out.extend_from_slice(&self.bytes);
            n += 1;
        }
        n
    }

    /// Ends the interval: its counts join the totals and it starts empty.
    pub fn end_interval(&mut self) {
        for (t, h) in self.total.iter_mut().zip(self.interval.iter_mut()) {
            // Same bounds on both sides, so adding cannot fail.
            let _ = t.add(&*h);
            h.reset();
        }
    }

    /// p50 / p99 / p99.9 / max (ns) and count per stage over the run, for the summary.
    pub fn summary(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        for ((_, name), h) in self.stages.iter().zip(&self.total) {
            m.insert(
                (*name).to_string(),
                serde_json::json!({
                    "count": h.len(),
                    "p50_ns": h.value_at_quantile(0.5),
                    "p99_ns": h.value_at_quantile(0.99),
                    "p999_ns": h.value_at_quantile(0.999),
                    "max_ns": h.max(),
                }),
            );
        }
        serde_json::Value::Object(m)
    }
}

impl Latency<6> {
    /// Records one sidecar result: `opened`, `last` (last part's arrival) and `published`
    /// ns, and the monitors' compute ns (probe, attention, SAFE, whole).
    pub fn record(&mut self, opened: u64, last: u64, published: u64, compute: [u64; 4]) {
        let values = [
            last.saturating_sub(opened),
            published.saturating_sub(last),
            compute[0],
            compute[1],
            compute[2],
            published.saturating_sub(opened),
        ];
        for (i, v) in values.into_iter().enumerate() {
            self.record_stage(i, v);
        }
    }
}

/// An HdrHistogram interval log (`--hist-log`).
pub type IntervalLog<'a, 'b, W> = hdrhistogram::serialization::interval_log::IntervalLogWriter<
    'a,
    'b,
    W,
    hdrhistogram::serialization::V2DeflateSerializer,
>;

impl<const N: usize> Latency<N> {
    /// Appends the interval's non-empty histograms to `log`, each tagged with its stage's
    /// name after `prefix`; interval times count from `epoch_ns`.
    pub fn write_intervals<W: std::io::Write>(
        &self,
        log: &mut IntervalLog<'_, '_, W>,
        prefix: &str,
        (start_ns, end_ns): (u64, u64),
        epoch_ns: u64,
    ) -> Result<(), std::io::Error> {
        use hdrhistogram::serialization::interval_log::Tag;
        for (i, (_, name)) in self.stages.iter().enumerate() {
            let Some(h) = self.interval(i).filter(|h| !h.is_empty()) else {
                continue;
            };
            let start = std::time::Duration::from_nanos(start_ns.saturating_sub(epoch_ns));
            let len = std::time::Duration::from_nanos(end_ns.saturating_sub(start_ns));
            let tag = format!("{prefix}{name}");
            log.write_histogram(h, start, len, Tag::new(&tag))
                .map_err(|e| std::io::Error::other(format!("{e:?}")))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_schemas::StatsHeader;

    #[test]
    fn an_interval_round_trips_through_a_stats_payload_and_joins_the_totals() {
        let mut l = Latency::default();
        for k in 0..100u64 {
            l.record(1000, 1000 + 10 * k, 1000 + 10 * k + 5_000, [1, 2, 3, 4]);
        }
        let mut payload = Vec::new();
        let n = l.stats_payload(&mut payload);
        assert_eq!(n, 6);
        let h = StatsHeader {
            n_histograms: n,
            ..Default::default()
        };
        let got = crate::logfile::stats::stage_latencies(&h, &payload);
        let critical = got[1].as_ref().expect("decodes");
        assert_eq!((critical.stage, critical.count), (2, 100));
        assert!(critical.p50_ns.abs_diff(5_000) <= 5, "{}", critical.p50_ns);
        l.end_interval();
        assert!(l.interval(1).is_some_and(|h| h.is_empty()));
        assert_eq!(l.total(1).map(|h| h.len()), Some(100));
        assert_eq!(l.summary()["critical_path"]["count"], 100);
    }
}
