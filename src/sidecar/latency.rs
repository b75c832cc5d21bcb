//! The sidecar's latency stages in HdrHistogram form: for every published result, how long
//! its frames took to join (first frame → last part), the critical path (last part → result
//! published: what the router waits for), each monitor's compute time, and the whole
//! (first frame → published). Histograms are preallocated (1 ns – 60 s, 3 significant digits),
//! so recording never allocates; once per stats period the interval's histograms are
//! serialized into a `stats` payload (records of stage id, length, HdrHistogram V2), added to
//! the run's totals and reset.

use hdrhistogram::serialization::{Serializer, V2Serializer};
use hdrhistogram::Histogram;

/// Stage ids as `stats` frames carry them, with the names logs and summaries use.
pub const STAGES: [(u32, &str); 6] = [
    (1, "join"),
    (2, "critical_path"),
    (3, "probe"),
    (4, "attention"),
    (5, "safe"),
    (6, "total"),
];

/// Latest value a histogram keeps exactly (larger ones are clamped to it).
const MAX_NS: u64 = 60_000_000_000;

fn histogram() -> Histogram<u64> {
    // Constant bounds (1 ≤ low, high ≥ 2·low, 3 digits): valid by construction.
    Histogram::new_with_bounds(1, MAX_NS, 3).expect("constant histogram bounds")
}

/// Per-stage histograms of the current interval and of the whole run.
pub struct Latency {
    interval: [Histogram<u64>; STAGES.len()],
    total: [Histogram<u64>; STAGES.len()],
    serializer: V2Serializer,
}

impl Default for Latency {
    fn default() -> Self {
        Latency {
            interval: std::array::from_fn(|_| histogram()),
            total: std::array::from_fn(|_| histogram()),
            serializer: V2Serializer::new(),
        }
    }
}

impl Latency {
    /// Records one result: `opened`, `last` (last part's arrival) and `published` ns, and
    /// the monitors' compute ns (probe, attention, SAFE, whole).
    pub fn record(&mut self, opened: u64, last: u64, published: u64, compute: [u64; 4]) {
        let values = [
            last.saturating_sub(opened),
            published.saturating_sub(last),
            compute[0],
            compute[1],
            compute[2],
            published.saturating_sub(opened),
        ];
        for (h, v) in self.interval.iter_mut().zip(values) {
            h.saturating_record(v.clamp(1, MAX_NS));
        }
    }

    /// The interval's histogram of stage `i` (index into [`STAGES`]).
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
        let mut bytes = Vec::new();
        for ((id, _), h) in STAGES.iter().zip(&self.interval) {
            if h.is_empty() {
                continue;
            }
            bytes.clear();
            if self.serializer.serialize(h, &mut bytes).is_err() {
                continue;
            }
            out.extend_from_slice(&id.to_le_bytes());
            out.extend_from_slice(&(bytes.len() as u32).to_le_bytes());
            out.extend_from_slice(&bytes);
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
        for ((_, name), h) in STAGES.iter().zip(&self.total) {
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
