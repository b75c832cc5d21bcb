//! `vigil replay`: recorded logs through the sidecar's monitors ([`vigil::offline::replay`]).
//! Files of one recording run (a rotated set) are read in order as one run; runs are replayed
//! `--jobs` at a time, each with its own monitors. Every replayed result is compared with the
//! live one in the log, labelled with its episode's outcome and the simulator's truth, and
//! written as a CSV row (`--csv`) and as a vigil log (`--out`: the replayed `monitor` frames,
//! the `truth` of the same attempts and the episodes' ends). The summary counts how many
//! results are bit for bit the live ones.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use clap::Args as ClapArgs;
use ipc_schemas::*;
use serde_json::json;
use vigil::clock::ManualClock;
use vigil::logfile::meta;
use vigil::logfile::reader::{run_metadata, ChannelInfo, LogReader, MessageMeta, Visitor};
use vigil::offline::replay::{HiddenFrom, Lane, ReplayCounters, Replayer, Row, RowKey, RowSink};
use vigil::sidecar::monitor::Monitor;

use super::sidecar::JudgeArgs;
use super::{emit, millis, parse_source};
use crate::Failure;

mod output;

use output::{CsvOut, LogOut};

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// Logs to replay; recorded with `--tensors all` (the monitors need the tensors). Files of
    /// one recording run (a rotated set) are read in order as one run.
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    #[command(flatten)]
    pub judge: JudgeArgs,
    /// The source --models judges: base or strong.
    #[arg(long, default_value = "base", value_parser = parse_source)]
    pub source: Source,
    /// Write the replayed results as a vigil log: `monitor` frames, the `truth` of the same
    /// attempts and the episodes' `episode` frames.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write one CSV row per attempt: the replayed result, its comparison with the live one,
    /// the episode's outcome and the simulator's truth.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Runs replayed at once (0: one per core).
    #[arg(long, default_value_t = 1)]
    pub jobs: u16,
    /// Frames are fed in the order they were published, reordered within this many ms of
    /// the times the recorder received them.
    #[arg(long, default_value_t = 500, value_parser = millis())]
    pub reorder_ms: u64,
    /// Most frames held for reordering (beyond it the oldest goes first, counted).
    #[arg(long, default_value_t = 4096)]
    pub reorder_frames: usize,
    /// Exit 1 unless every live result in the logs is replayed bit for bit (results that one
    /// side judged at a deadline aside, counted as `timing`, and later results of their
    /// episode that differ only in the SAFE score and lift window carried from there,
    /// `after_timing`).
    #[arg(long)]
    pub require_equal: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// One recording run: its files in order.
struct Run {
    files: Vec<PathBuf>,
    messages: Option<u64>,
    /// Where its hidden states are: full frames (`--tensors all`) or pooled records.
    hidden: HiddenFrom,
    /// Recorded with `--tensors pooled`: no attention tensors at all.
    pooled: bool,
}

/// Groups the logs into runs (same recorder process and start), each in the order given.
fn runs(logs: &[PathBuf]) -> Result<Vec<Run>, Failure> {
    let mut runs: Vec<(String, Run)> = Vec::new();
    for path in logs {
        let m = run_metadata(path).map_err(Failure::usage)?;
        if m.is_empty() {
            return Err(Failure::usage(anyhow::anyhow!(
                "{}: no `{}` record: not a vigil log",
                path.display(),
                meta::RUN
            )));
        }
        let policy = m.get("tensors").map(String::as_str);
        let hidden = match policy {
            Some("all") => HiddenFrom::Frames,
            // Every hidden frame's pooled record; full tensors (attention's) at most around
            // triggers.
            Some("pooled") | Some("window") => HiddenFrom::Pooled,
            other => {
                return Err(Failure::usage(anyhow::anyhow!(
                    "{}: recorded with --tensors {}: the monitors need every frame's tensors, or the probe and SAFE their pooled rows (record with --tensors all or pooled)",
                    path.display(),
                    other.unwrap_or("?")
                )))
            }
        };
        let id = format!(
            "{}/{}",
            m.get("pid").map_or("", String::as_str),
            m.get("started_unix_ns").map_or("", String::as_str)
        );
        let count = LogReader::open(path)
            .ok()
            .and_then(|r| r.statistics().map(|s| s.message_count));
        match runs.iter_mut().find(|(k, _)| *k == id) {
            Some((_, run)) => {
                run.files.push(path.clone());
                run.messages = run.messages.zip(count).map(|(a, b)| a + b);
            }
            None => runs.push((
                id,
                Run {
                    files: vec![path.clone()],
                    messages: count,
                    hidden,
                    pooled: policy == Some("pooled"),
                },
            )),
        }
    }
    Ok(runs.into_iter().map(|(_, r)| r).collect())
}

/// Rows to the CSV and the log, counted against the run.
struct Outputs<'a> {
    run: usize,
    csv: Option<&'a Mutex<CsvOut>>,
    log: Option<&'a LogOut>,
    /// The first differing attempts, for the summary.
    differ: Vec<serde_json::Value>,
}

impl RowSink for Outputs<'_> {
    fn row(&mut self, key: RowKey, row: &Row) -> Result<(), String> {
        let cmp = row.comparison();
        if matches!(
            cmp,
            Some(vigil::offline::replay::Comparison::Differ)
                | Some(vigil::offline::replay::Comparison::LiveOnly)
        ) && self.differ.len() < 5
        {
            self.differ.push(json!({
                "attempt": [key.1, key.2, key.3],
                "comparison": cmp,
                "replayed": row.replayed.map(|m| format!("{m:?}")),
                "live": row.live.map(|m| format!("{m:?}")),
            }));
        }
        if let Some(csv) = self.csv {
            let mut c = csv
                .lock()
                .map_err(|_| "the CSV writer panicked".to_string())?;
            c.row(self.run, key, row).map_err(|e| e.to_string())?;
        }
        if let Some(log) = self.log {
            log.row(row)?;
        }
        Ok(())
    }

    fn episode(&mut self, h: &EpisodeHeader) -> Result<(), String> {
        match self.log {
            Some(log) => log.episode(h),
            None => Ok(()),
        }
    }
}

/// Reads one run's files through a replayer into `out`.
struct Feed<'a, 'o> {
    replayer: &'a mut Replayer,
    out: &'a mut Outputs<'o>,
    bar: &'a indicatif::ProgressBar,
}

impl Visitor for Feed<'_, '_> {
    fn message(&mut self, c: &ChannelInfo, m: MessageMeta, data: &[u8]) -> Result<(), String> {
        self.bar.inc(1);
        self.replayer.message(c, m, data, self.out)
    }
}

/// What one run gave.
struct RunReport {
    files: Vec<PathBuf>,
    counters: ReplayCounters,
    lanes: Vec<serde_json::Value>,
    differ: Vec<serde_json::Value>,
    seconds: f64,
}

fn replay_run(
    a: &Args,
    index: usize,
    run: &Run,
    outs: (Option<&Mutex<CsvOut>>, Option<&LogOut>),
    bar: &indicatif::ProgressBar,
) -> Result<RunReport, Failure> {
    let started = Instant::now();
    let backend = a.judge.backend()?;
    let loaded = a.judge.load(a.source, &backend)?;
    let clock = Arc::new(ManualClock::new(0));
    let settings = a.judge.settings();
    let lanes = loaded
        .into_iter()
        .map(|l| {
            let inputs = l.models.inputs();
            let monitor = Monitor::new(l.models, l.thresholds.thresholds, settings, clock.clone());
            Lane::new(monitor, inputs)
        })
        .collect();
    let mut replayer = Replayer::new(lanes, clock, a.reorder_ms * 1_000_000, a.reorder_frames)?;
    replayer.read_hidden_from(run.hidden);
    let mut out = Outputs {
        run: index,
        csv: outs.0,
        log: outs.1,
        differ: Vec::new(),
    };
    for path in &run.files {
        let mut reader = LogReader::open(path).map_err(Failure::usage)?;
        let mut feed = Feed {
            replayer: &mut replayer,
            out: &mut out,
            bar,
        };
        let report = reader.read(&mut feed).map_err(anyhow::Error::from)?;
        if let Some(why) = report.stopped {
            vigil::diag!(
                vigil::diag::Level::Warn,
                "vigil-replay",
                "{}: read stopped early: {why}",
                path.display()
            );
        }
    }
    replayer.finish(&mut out).map_err(|e| anyhow::anyhow!(e))?;
    let lanes = replayer
        .lanes()
        .iter()
        .map(|l| {
            json!({
                "source": l.monitor.source().as_str(),
                "counters": l.monitor.counters,
                "join": l.monitor.join_counters(),
            })
        })
        .collect();
    Ok(RunReport {
        files: run.files.clone(),
        counters: replayer.counters.clone(),
        lanes,
        differ: out.differ,
        seconds: started.elapsed().as_secs_f64(),
    })
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let runs = runs(&a.logs)?;
    // Models are checked once before any thread starts, so a bad directory is one usage error.
    let backend = a.judge.backend()?;
    let loaded = a.judge.load(a.source, &backend)?;
    let attention = loaded.iter().any(|l| {
        l.models
            .inputs()
            .iter()
            .any(|&(s, _)| s == Signal::KVis || s == Signal::QAct)
    });
    if let Some(r) = runs.iter().find(|r| attention && r.pooled) {
        return Err(Failure::usage(anyhow::anyhow!(
            "{}: recorded with --tensors pooled: the attention monitor needs every step's k_vis and q_act (record with --tensors all), or replay the probe and SAFE alone with a models directory without attention.toml",
            r.files[0].display()
        )));
    }
    let prefix = output::services_of(&a.logs[0]);
    let csv = a
        .csv
        .as_deref()
        .map(|p| CsvOut::create(p).map(Mutex::new))
        .transpose()
        .map_err(Failure::usage)?;
    let sources: Vec<Source> = loaded.iter().map(|l| l.source).collect();
    // What the base VLA's frames were scored for, so a calibration from the output can check it.
    let model_ids: Vec<u64> = loaded
        .iter()
        .filter(|l| l.source == Source::Base)
        .map(|l| l.models.calibrated_for())
        .collect();
    drop(loaded);
    let log = a
        .out
        .as_deref()
        .map(|p| LogOut::create(p, &prefix, &sources, &a.logs, &model_ids))
        .transpose()?;
    let total: Option<u64> = runs.iter().map(|r| r.messages).sum();
    let bar = match total {
        Some(n) => indicatif::ProgressBar::new(n),
        None => indicatif::ProgressBar::new_spinner(),
    };
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{elapsed_precise} [{bar:40}] {percent}% of the messages, eta {eta}",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    let jobs = match a.jobs {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => usize::from(n),
    }
    .min(runs.len());
    let started = Instant::now();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let reports: Mutex<Vec<(usize, Result<RunReport, Failure>)>> = Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(run) = runs.get(i) else { break };
                let r = replay_run(a, i, run, (csv.as_ref(), log.as_ref()), &bar);
                if let Ok(mut v) = reports.lock() {
                    v.push((i, r));
                }
            });
        }
    });
    bar.finish_and_clear();
    let mut reports = reports
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a replay thread panicked"))?;
    reports.sort_by_key(|r| r.0);
    let mut done = Vec::new();
    for (_, r) in reports {
        done.push(r?);
    }
    if let Some(csv) = csv {
        csv.into_inner()
            .map_err(|_| anyhow::anyhow!("the CSV writer panicked"))?
            .finish()?;
    }
    let written = log.map(LogOut::finish).transpose()?;
    summarize(a, &done, written, started.elapsed().as_secs_f64())
}

fn summarize(
    a: &Args,
    done: &[RunReport],
    written: Option<serde_json::Value>,
    seconds: f64,
) -> Result<(), Failure> {
    let mut cmp: BTreeMap<String, u64> = BTreeMap::new();
    let (mut bytes, mut results, mut unusable) = (0u64, 0u64, 0u64);
    for r in done {
        for (k, v) in &r.counters.comparisons {
            *cmp.entry(k.clone()).or_default() += v;
        }
        bytes += r.counters.bytes;
        results += r.counters.replayed_results;
        unusable += r.counters.unusable.values().sum::<u64>();
    }
    let get = |k: &str| cmp.get(k).copied().unwrap_or(0);
    let summary = json!({
        "event": "summary",
        "runs": done.iter().map(|r| json!({
            "files": r.files,
            "counters": r.counters,
            "lanes": r.lanes,
            "first_differences": r.differ,
            "seconds": r.seconds,
        })).collect::<Vec<_>>(),
        "comparisons": cmp,
        "replayed_results": results,
        "unusable_frames": unusable,
        "seconds": seconds,
        "mb_per_s": bytes as f64 / 1e6 / seconds.max(1e-9),
        "results_per_s": results as f64 / seconds.max(1e-9),
        "out": written,
        "csv": a.csv,
    });
    if a.json {
        emit(&summary);
    } else {
        let mut o = std::io::stdout().lock();
        let _ = writeln!(
            o,
            "replayed {results} results from {} run(s) in {seconds:.1} s ({:.0} MB/s): {} equal to the live ones, {} differ, {} at a deadline (timing), {} live only, {} replay only; {unusable} frames unusable",
            done.len(),
            bytes as f64 / 1e6 / seconds.max(1e-9),
            get("equal"),
            get("differ"),
            get("timing"),
            get("live_only"),
            get("replay_only"),
        );
    }
    if a.require_equal && (get("differ") + get("live_only") > 0 || get("equal") == 0) {
        return Err(Failure {
            code: 1,
            error: anyhow::anyhow!(
                "{} results differ from the live ones and {} live results were not replayed ({} equal)",
                get("differ"),
                get("live_only"),
                get("equal")
            ),
        });
    }
    Ok(())
}
