//! Latency histograms offline: the stage histograms vigil's processes keep, read back from an
//! HdrHistogram interval log (`vigil sidecar --hist-log`) or from the `stats` frames of a
//! vigil log, merged per process, source and stage over the whole run, and turned into
//! percentiles, a coordinated-omission-corrected view and a percentile plot.
//!
//! Data flow: [`read_interval_log`] / [`read_vigil_log`] → [`Run`] (one merged histogram per
//! [`SeriesKey`]) → [`Percentiles::of`] (optionally on [`corrected`] histograms) → tables and
//! [`svg`]. Histograms keep vigil's bounds (1 ns – 60 s, 3 significant digits), so merging
//! never fails on a value a process could record.

use std::collections::BTreeMap;
use std::path::Path;

use base64::Engine as _;
use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
use hdrhistogram::serialization::Deserializer;
use hdrhistogram::Histogram;
use ipc_schemas::{ProcessKind, Signal, Source, StatsHeader};

use crate::latency::{ROUTER_STAGES, SIDECAR_STAGES};
use crate::logfile::codec::Codec;
use crate::logfile::payload::assemble;
use crate::logfile::reader::{ChannelInfo, LogReader, MessageMeta, ReadError, Visitor};

/// Which histogram: process, source, stage.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
pub struct SeriesKey {
    pub process: String,
    pub source: String,
    pub stage: String,
}

impl std::fmt::Display for SeriesKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}/{}", self.process, self.source, self.stage)
    }
}

/// One run's histograms, merged over its intervals.
#[derive(Clone, Debug, Default)]
pub struct Run {
    pub series: BTreeMap<SeriesKey, Histogram<u64>>,
    pub intervals: u64,
}

/// Why histograms could not be read.
#[derive(Debug, thiserror::Error)]
pub enum HistError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: line {line} of the interval log: {why}")]
    IntervalLog {
        path: String,
        line: u64,
        why: String,
    },
    #[error(transparent)]
    Log(#[from] ReadError),
    #[error("{path}: holds no latency histograms (an interval log from --hist-log, or a vigil log with `stats` frames)")]
    Empty { path: String },
}

fn histogram() -> Histogram<u64> {
    // Constant bounds, valid by construction; the processes' own.
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("constant histogram bounds")
}

impl Run {
    fn add(&mut self, key: SeriesKey, h: &Histogram<u64>) {
        let into = self.series.entry(key).or_insert_with(histogram);
        // A value beyond the bounds (another tool's log) is clamped rather than refused.
        if into.add(h).is_err() {
            for v in h.iter_recorded() {
                into.saturating_record_n(v.value_iterated_to(), v.count_at_value());
            }
        }
    }
}

/// The name of a stage id of a `stats` frame.
pub fn stage_name(id: u32) -> Option<&'static str> {
    SIDECAR_STAGES
        .iter()
        .chain(ROUTER_STAGES.iter())
        .find(|(i, _)| *i == id)
        .map(|(_, n)| *n)
}

/// Reads an interval log's histograms, tagged `[<source>_]<stage>` as the sidecar writes
/// them; untagged intervals are stage `all`. `process` names the process that wrote it.
pub fn read_interval_log(path: &Path, process: &str, primary: &str) -> Result<Run, HistError> {
    let bytes = std::fs::read(path).map_err(|source| HistError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let mut run = Run::default();
    let mut de = Deserializer::new();
    let b64 = base64::engine::general_purpose::STANDARD;
    for (line, entry) in IntervalLogIterator::new(&bytes).enumerate() {
        let bad = |why: String| HistError::IntervalLog {
            path: path.display().to_string(),
            line: line as u64 + 1,
            why,
        };
        let LogEntry::Interval(ih) = entry.map_err(|e| bad(format!("{e:?}")))? else {
            continue;
        };
        let raw = b64
            .decode(ih.encoded_histogram())
            .map_err(|e| bad(format!("base64: {e}")))?;
        let h: Histogram<u64> = de
            .deserialize(&mut &raw[..])
            .map_err(|e| bad(format!("histogram: {e:?}")))?;
        let tag = ih.tag().map_or("all", |t| t.as_str());
        let (source, stage) = match tag.split_once('_') {
            Some((s, rest)) if Source::from_name(s).is_some() => (s, rest),
            _ => (primary, tag),
        };
        run.add(
            SeriesKey {
                process: process.to_string(),
                source: source.to_string(),
                stage: stage.to_string(),
            },
            &h,
        );
        run.intervals += 1;
    }
    if run.series.is_empty() {
        return Err(HistError::Empty {
            path: path.display().to_string(),
        });
    }
    Ok(run)
}

struct StatsVisitor {
    codec: Codec,
    de: Deserializer,
    run: Run,
    payload: Vec<u8>,
    undecodable: u64,
}

impl Visitor for StatsVisitor {
    fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
        if c.signal != Some(Signal::Stats)
            || c.metadata
                .get(crate::logfile::meta::KIND)
                .map(String::as_str)
                != Some("frame")
        {
            return Ok(());
        }
        let Ok(f) = self.codec.decode_frame(Signal::Stats, data) else {
            self.undecodable += 1;
            return Ok(());
        };
        let Ok(h) = bytemuck::try_pod_read_unaligned::<StatsHeader>(&f.header) else {
            self.undecodable += 1;
            return Ok(());
        };
        if assemble(Signal::Stats, &f.header, &f.tensors, &mut self.payload).is_err() {
            self.undecodable += 1;
            return Ok(());
        }
        let process = ProcessKind::try_from(h.process).map_or("unknown", ProcessKind::as_str);
        let source = Source::try_from(h.common.source).map_or("unknown", Source::as_str);
        let mut rest = &self.payload[..];
        let mut any = false;
        for _ in 0..h.n_histograms {
            let Some((head, tail)) = rest.split_at_checked(8) else {
                break;
            };
            let id = u32::from_le_bytes([head[0], head[1], head[2], head[3]]);
            let len = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as usize;
            let Some((bytes, tail)) = tail.split_at_checked(len) else {
                break;
            };
            rest = tail;
            let Ok(hist) = self.de.deserialize::<u64, _>(&mut &bytes[..]) else {
                self.undecodable += 1;
                continue;
            };
            let stage = stage_name(id).map_or_else(|| format!("stage_{id}"), str::to_string);
            self.run.add(
                SeriesKey {
                    process: process.to_string(),
                    source: source.to_string(),
                    stage,
                },
                &hist,
            );
            any = true;
        }
        self.run.intervals += u64::from(any);
        Ok(())
    }
}

/// Reads the latency histograms of a vigil log's `stats` frames (every process that
/// published them while it was recorded); frames that do not decode are counted.
pub fn read_vigil_log(path: &Path) -> Result<(Run, u64), HistError> {
    let mut v = StatsVisitor {
        codec: Codec::new().map_err(|e| HistError::IntervalLog {
            path: path.display().to_string(),
            line: 0,
            why: e.to_string(),
        })?,
        de: Deserializer::new(),
        run: Run::default(),
        payload: Vec::new(),
        undecodable: 0,
    };
    LogReader::open(path)?.read(&mut v)?;
    if v.run.series.is_empty() {
        return Err(HistError::Empty {
            path: path.display().to_string(),
        });
    }
    Ok((v.run, v.undecodable))
}

/// A histogram corrected for coordinated omission: every value above the expected interval
/// (the VLA's control period) also stands for the samples that would have been taken while
/// it lasted (HdrHistogram's `copyCorrectedForCoordinatedOmission`).
pub fn corrected(h: &Histogram<u64>, period_ns: u64) -> Histogram<u64> {
    h.clone_correct(period_ns)
}

/// A histogram's summary, ns.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub min: u64,
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub p999: u64,
    pub max: u64,
    pub mean: f64,
}

impl Percentiles {
    pub fn of(h: &Histogram<u64>) -> Percentiles {
        Percentiles {
            count: h.len(),
            min: h.min(),
            p50: h.value_at_quantile(0.5),
            p90: h.value_at_quantile(0.9),
            p99: h.value_at_quantile(0.99),
            p999: h.value_at_quantile(0.999),
            max: h.max(),
            mean: h.mean(),
        }
    }
}

/// Percentile plot points of `h`: (1 / (1 − q), value ns), q from 0 up to the last sample, as
/// HdrHistogram's percentile distribution reports them (5 ticks per halving).
pub fn percentile_points(h: &Histogram<u64>) -> Vec<(f64, u64)> {
    let mut pts = Vec::new();
    if h.is_empty() {
        return pts;
    }
    for v in h.iter_quantiles(5) {
        let q = v.quantile_iterated_to();
        if q >= 1.0 {
            break;
        }
        pts.push((1.0 / (1.0 - q), v.value_iterated_to()));
    }
    // The maximum at the percentile of the last sample, never left of the curve before it.
    let x_last = (h.len() as f64 + 1.0).max(pts.last().map_or(1.0, |p| p.0));
    pts.push((x_last, h.max()));
    pts
}

/// A percentile plot (latency against percentile, both axes logarithmic) of `series`, as SVG.
pub fn svg(title: &str, series: &[(String, &Histogram<u64>)]) -> String {
    const W: f64 = 900.0;
    const H: f64 = 520.0;
    const L: f64 = 90.0;
    const R: f64 = 260.0;
    const T: f64 = 40.0;
    const B: f64 = 60.0;
    const COLORS: [&str; 8] = [
        "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf",
    ];
    let curves: Vec<(String, Vec<(f64, u64)>)> = series
        .iter()
        .map(|(n, h)| (n.clone(), percentile_points(h)))
        .collect();
    let xmax = curves
        .iter()
        .flat_map(|(_, p)| p.iter().map(|q| q.0))
        .fold(10.0f64, f64::max);
    let (ymin, ymax) = curves
        .iter()
        .flat_map(|(_, p)| p.iter().map(|q| q.1.max(1) as f64))
        .fold((f64::MAX, 1.0f64), |(a, b), v| (a.min(v), b.max(v)));
    let ymin = if ymin == f64::MAX { 1.0 } else { ymin };
    let (ly0, ly1) = (
        ymin.log10().floor(),
        ymax.log10().ceil().max(ymin.log10().floor() + 1.0),
    );
    let lx1 = xmax.log10().ceil().max(1.0);
    let x = |v: f64| L + (v.max(1.0).log10() / lx1) * (W - L - R);
    let y = |v: f64| H - B - ((v.max(1.0).log10() - ly0) / (ly1 - ly0)) * (H - T - B);
    let mut s = String::new();
    s.push_str(&format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" viewBox=\"0 0 {W} {H}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{}\" y=\"24\" font-size=\"15\">{}</text>\n",
        L,
        xml(title)
    ));
    for d in 0..=(lx1 as i32) {
        let px = x(10f64.powi(d));
        let q = 100.0 * (1.0 - 10f64.powi(-d));
        s.push_str(&format!(
            "<line x1=\"{px:.1}\" y1=\"{T}\" x2=\"{px:.1}\" y2=\"{}\" stroke=\"#ddd\"/><text x=\"{px:.1}\" y=\"{}\" text-anchor=\"middle\">{}%</text>\n",
            H - B,
            H - B + 18.0,
            trim(q)
        ));
    }
    for d in (ly0 as i32)..=(ly1 as i32) {
        let py = y(10f64.powi(d));
        s.push_str(&format!(
            "<line x1=\"{L}\" y1=\"{py:.1}\" x2=\"{}\" y2=\"{py:.1}\" stroke=\"#ddd\"/><text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>\n",
            W - R,
            L - 6.0,
            py + 4.0,
            duration(10f64.powi(d))
        ));
    }
    s.push_str(&format!(
        "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">percentile</text>\n<text x=\"18\" y=\"{:.1}\" transform=\"rotate(-90 18 {:.1})\" text-anchor=\"middle\">latency</text>\n",
        (L + W - R) / 2.0,
        H - 16.0,
        (T + H - B) / 2.0,
        (T + H - B) / 2.0
    ));
    for (i, (name, pts)) in curves.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        let path: Vec<String> = pts
            .iter()
            .map(|&(q, v)| format!("{:.1},{:.1}", x(q), y(v as f64)))
            .collect();
        s.push_str(&format!(
            "<polyline fill=\"none\" stroke=\"{color}\" stroke-width=\"1.8\" points=\"{}\"/>\n<rect x=\"{}\" y=\"{}\" width=\"14\" height=\"3\" fill=\"{color}\"/><text x=\"{}\" y=\"{}\">{}</text>\n",
            path.join(" "),
            W - R + 14.0,
            T + 16.0 * i as f64 + 6.0,
            W - R + 34.0,
            T + 16.0 * i as f64 + 10.0,
            xml(name)
        ));
    }
    s.push_str("</svg>\n");
    s
}

fn xml(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

fn trim(q: f64) -> String {
    let t = format!("{q:.4}");
    t.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// A duration in ns as the plot's axis says it.
pub fn duration(ns: f64) -> String {
    match ns {
        v if v >= 1e9 => format!("{} s", trim(v / 1e9)),
        v if v >= 1e6 => format!("{} ms", trim(v / 1e6)),
        v if v >= 1e3 => format!("{} µs", trim(v / 1e3)),
        v => format!("{} ns", trim(v)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_and_the_corrected_view_follow_hdrhistogram() {
        let mut h = histogram();
        for v in 1..=1000u64 {
            h.record(v * 1000).expect("record");
        }
        let p = Percentiles::of(&h);
        assert_eq!(p.count, 1000);
        assert!((499_000..=501_000).contains(&p.p50), "{p:?}");
        assert!((989_000..=991_000).contains(&p.p99), "{p:?}");
        // One stall of 100 ms at a 10 ms period stands for the 9 samples it hid.
        let mut s = histogram();
        s.record(1_000_000).expect("record");
        s.record(100_000_000).expect("record");
        let c = corrected(&s, 10_000_000);
        assert_eq!(c.len(), 2 + 9);
        assert!(Percentiles::of(&c).p50 > 10_000_000);
    }

    #[test]
    fn the_plot_names_every_series_and_spans_the_recorded_range() {
        let mut a = histogram();
        let mut b = histogram();
        for v in 1..=10_000u64 {
            a.record(v * 100).expect("record");
            b.record(v * 250).expect("record");
        }
        let svg = svg("t <1>", &[("a/x".into(), &a), ("b/y".into(), &b)]);
        assert!(svg.starts_with("<svg"), "{svg}");
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert!(svg.contains("a/x") && svg.contains("b/y") && svg.contains("t &lt;1&gt;"));
        assert!(svg.contains("99.99%"), "{svg}");
        let pts = percentile_points(&a);
        assert_eq!(pts.last().map(|p| p.1), Some(a.max()));
        assert!(pts.windows(2).all(|w| w[0].0 <= w[1].0 && w[0].1 <= w[1].1));
    }
}
