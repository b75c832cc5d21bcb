//! `vigil hist`: latency percentiles from the processes' own histograms
//! ([`vigil::offline::hist`]): HdrHistogram interval logs (`--hist-log`) or the `stats` frames
//! of vigil logs, one run per file, side by side, optionally corrected for coordinated
//! omission against the VLA's control period, and a percentile plot.

use std::io::Write;
use std::path::PathBuf;

use clap::Args as ClapArgs;
use serde_json::json;
use vigil::offline::hist::{
    corrected, duration, read_interval_log, read_vigil_log, svg, Percentiles, Run, SeriesKey,
};

use super::{emit, millis};
use crate::Failure;

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// Runs to compare: interval logs written with `--hist-log`, or vigil logs (MCAP) whose
    /// `stats` frames carry the processes' histograms. One run per file, in this order.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Correct for coordinated omission against this expected interval (the VLA's control
    /// period, ms): a value above it also stands for the samples it held up.
    #[arg(long, value_parser = millis())]
    pub period_ms: Option<u64>,
    /// Only the stages named (repeatable; e.g. `critical_path`, `decision`).
    #[arg(long = "stage")]
    pub stages: Vec<String>,
    /// The process that wrote an interval log (they do not say).
    #[arg(long, default_value = "sidecar")]
    pub process: String,
    /// The source an interval log's untagged stages belong to (the sidecar's --source).
    #[arg(long, default_value = "base")]
    pub source: String,
    /// Write a percentile plot of every series (SVG).
    #[arg(long)]
    pub svg: Option<PathBuf>,
    /// Print the percentiles as JSON.
    #[arg(long)]
    pub json: bool,
}

fn read(a: &Args, path: &std::path::Path) -> Result<Run, Failure> {
    let mut magic = [0u8; 8];
    let is_mcap = std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut magic))
        .is_ok()
        && &magic == b"\x89MCAP0\r\n";
    let run = if is_mcap {
        read_vigil_log(path).map(|(run, undecodable)| {
            if undecodable > 0 {
                vigil::diag!(
                    vigil::diag::Level::Warn,
                    "vigil-hist",
                    "{}: {undecodable} stats histograms did not decode",
                    path.display()
                );
            }
            run
        })
    } else {
        read_interval_log(path, &a.process, &a.source)
    };
    let mut run = run.map_err(Failure::usage)?;
    if !a.stages.is_empty() {
        run.series.retain(|k, _| a.stages.contains(&k.stage));
    }
    Ok(run)
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1e3)
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let runs: Vec<Run> = a
        .files
        .iter()
        .map(|p| read(a, p))
        .collect::<Result<_, _>>()?;
    let period = a.period_ms.map(|ms| ms * 1_000_000);
    let view = |h: &hdrhistogram::Histogram<u64>| match period {
        Some(p) => corrected(h, p),
        None => h.clone(),
    };
    let mut keys: Vec<&SeriesKey> = runs.iter().flat_map(|r| r.series.keys()).collect();
    keys.sort();
    keys.dedup();
    if a.json {
        let out: Vec<_> = a
            .files
            .iter()
            .zip(&runs)
            .map(|(f, r)| {
                let series: serde_json::Map<_, _> = r
                    .series
                    .iter()
                    .map(|(k, h)| {
                        let mut v = json!({"raw": Percentiles::of(h)});
                        if let Some(p) = period {
                            v["corrected"] = json!(Percentiles::of(&corrected(h, p)));
                        }
                        (k.to_string(), v)
                    })
                    .collect();
                json!({"file": f, "intervals": r.intervals, "series": series})
            })
            .collect();
        emit(&json!({"event": "hist", "period_ns": period, "runs": out}));
    } else {
        let mut o = std::io::stdout().lock();
        let _ = writeln!(
            o,
            "latency, µs{}",
            period.map_or(String::new(), |p| format!(
                " (corrected for coordinated omission at {})",
                duration(p as f64)
            ))
        );
        let _ = writeln!(
            o,
            "{:<36} {:>4} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
            "process/source/stage", "run", "count", "p50", "p90", "p99", "p99.9", "max"
        );
        for k in &keys {
            for (i, r) in runs.iter().enumerate() {
                let Some(h) = r.series.get(*k) else { continue };
                let p = Percentiles::of(&view(h));
                let _ = writeln!(
                    o,
                    "{:<36} {:>4} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
                    if i == 0 { k.to_string() } else { String::new() },
                    i + 1,
                    p.count,
                    us(p.p50),
                    us(p.p90),
                    us(p.p99),
                    us(p.p999),
                    us(p.max)
                );
            }
        }
        for (i, f) in a.files.iter().enumerate() {
            let _ = writeln!(o, "run {}: {}", i + 1, f.display());
        }
    }
    if let Some(path) = &a.svg {
        let mut views: Vec<(String, hdrhistogram::Histogram<u64>)> = Vec::new();
        for k in &keys {
            for (i, r) in runs.iter().enumerate() {
                if let Some(h) = r.series.get(*k) {
                    let label = if runs.len() > 1 {
                        format!("{} ({})", k, i + 1)
                    } else {
                        k.to_string()
                    };
                    views.push((label, view(h)));
                }
            }
        }
        let refs: Vec<(String, &hdrhistogram::Histogram<u64>)> =
            views.iter().map(|(n, h)| (n.clone(), h)).collect();
        let title = match period {
            Some(p) => format!(
                "vigil latency by percentile (corrected at {})",
                duration(p as f64)
            ),
            None => "vigil latency by percentile".to_string(),
        };
        std::fs::write(path, svg(&title, &refs))
            .map_err(|e| Failure::usage(anyhow::anyhow!("{}: {e}", path.display())))?;
    }
    Ok(())
}
