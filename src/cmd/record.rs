//! `vigil record`: the one MCAP writer. Subscribes to every vigil service of a robot (all
//! sources, services that appear later too) and writes one file per run, or a rotated set.
//! Runs until SIGINT/SIGTERM or `--duration`, then finishes the file and prints a summary.

use core::time::Duration;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use clap::{Args as ClapArgs, ValueEnum};
use core::cell::Cell;
use std::sync::atomic::Ordering;

use ipc_schemas::service::parse_service_name;
use ipc_schemas::validate::Limits;
use ipc_schemas::{service_name, Counter, ProcessKind, Signal, StatsHeader};
use serde_json::json;
use vigil::clock::{monotonic_ns, MonotonicClock};
use vigil::diag::Level;
use vigil::ipc::discover::ServiceInfo;
use vigil::ipc::watch::{RoundEnd, Watch};
use vigil::ipc::SignalPublisher;
use vigil::ipc::{create_node, IpcEnv};
use vigil::logfile::recorder::{RecordOptions, Recorder, ServiceDesc, TensorPolicy};
use vigil::logfile::recorder::{RecorderCounts, Summary};
use vigil::logfile::writer::{LogWriter, WriterOptions};
use vigil::logfile::{meta, LOG_FORMAT};

use super::outln;
use super::{emit, emit_live, lines_dropped};
use crate::Failure;

/// Chunk compression.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Compression {
    None,
    Lz4,
}

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// The MCAP file to write (with rotation, `_0000`, `_0001`… are inserted before `.mcap`).
    #[arg(long, default_value = "vigil.mcap")]
    pub out: PathBuf,
    /// First segment of the service names.
    #[arg(long, default_value = "vigil")]
    pub prefix: String,
    /// Robot whose services are recorded.
    #[arg(long, default_value = "robot0")]
    pub robot: String,
    /// Which tensors to keep: per-role hidden means every step (pooled), plus full tensors
    /// around triggers (window) or always (all), or no tensors at all (none).
    #[arg(long, value_parser = super::named::<TensorPolicy>(), default_value = "pooled")]
    pub tensors: TensorPolicy,
    /// K of `--tensors window`: steps kept before and after each trigger.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(0..=1_000_000))]
    pub window: u64,
    /// Most full-tensor frames the flight recorder holds (`--tensors window`); the oldest are
    /// evicted early (written as headers) and counted beyond it.
    #[arg(long, default_value_t = 4096, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub window_frames: u64,
    /// Most MB of payload the flight recorder holds (`--tensors window`).
    #[arg(long, default_value_t = 1024, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub window_mb: u64,
    /// Chunk compression (float tensors barely compress).
    #[arg(long, value_enum, default_value = "none")]
    pub compression: Compression,
    /// Uncompressed KiB per chunk.
    #[arg(long, default_value_t = 1024, value_parser = clap::value_parser!(u64).range(1..=1 << 20))]
    pub chunk_kib: u64,
    /// Flush (and write the recorder's counters) this often, ms.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=3_600_000))]
    pub flush_ms: u64,
    /// fdatasync after every flush.
    #[arg(long)]
    pub sync: bool,
    /// Start a new file after this many MB.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=1_000_000_000))]
    pub rotate_mb: Option<u64>,
    /// Start a new file after this many seconds.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=10_000_000))]
    pub rotate_secs: Option<u64>,
    /// Frames the writer's queue holds before new ones are dropped (and counted).
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..=1 << 20))]
    pub queue: u64,
    /// MB of payload the writer's queue holds at most; the pool of reusable buffers keeps as
    /// much again (with --window-mb, this bounds the recorder's memory).
    #[arg(long, default_value_t = 512, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub queue_mb: u64,
    /// Seconds to record (0: until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0.0, value_parser = super::seconds)]
    pub duration: f64,
    /// Subscribe to these services before any publisher exists, so their first frames are
    /// recorded: `<source>/<signal>[/<layer>]`, e.g. `base/hidden/8`, `shared/episode`
    /// (repeatable; other services are still discovered as they appear).
    #[arg(long = "expect")]
    pub expect: Vec<String>,
    /// Publish the recorder's counters on the robot's `stats` service this often, ms (0:
    /// never): frames in, messages flushed, drops, rejects, missing steps, errors.
    #[arg(long, default_value_t = 1000, value_parser = super::millis())]
    pub stats_ms: u64,
    /// Extra run metadata, KEY=VALUE (e.g. profile=openvla); repeatable.
    #[arg(long = "meta", value_parser = parse_kv)]
    pub meta: Vec<(String, String)>,
    /// Policy file to store with the run (checked first).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Thresholds file to store with the run.
    #[arg(long)]
    pub thresholds: Option<PathBuf>,
    /// Model directory whose manifests (*.json, *.toml) are stored with the run.
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

fn parse_kv(s: &str) -> Result<(String, String), String> {
    s.split_once('=')
        .filter(|(k, _)| !k.is_empty())
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .ok_or_else(|| format!("expected KEY=VALUE, got {s:?}"))
}

/// Port name of the recorder's subscribers: publishers wait for it (`vigil sim --wait-for`).
pub const PORT_NAME: &str = "vigil-record";

/// Services are looked up again this often, so late publishers are picked up.
const ROUND: Duration = Duration::from_millis(200);

fn read_input(path: &Path) -> Result<Vec<u8>, Failure> {
    std::fs::read(path)
        .map_err(|e| Failure::usage(anyhow::anyhow!("cannot read {}: {e}", path.display())))
}

type Attachments = Vec<(String, String, Vec<u8>)>;

/// Run metadata and the files stored with it.
fn run_record(a: &Args) -> Result<(BTreeMap<String, String>, Attachments), Failure> {
    let mut m = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        m.insert(k.to_string(), v);
    };
    put("vigil_version", env!("CARGO_PKG_VERSION").into());
    put("schema_version", ipc_schemas::SCHEMA_VERSION.to_string());
    put(meta::LOG_FORMAT, LOG_FORMAT.into());
    put("prefix", a.prefix.clone());
    put("robot", a.robot.clone());
    put("tensors", a.tensors.as_str().into());
    put("window", a.window.to_string());
    put("compression", format!("{:?}", a.compression).to_lowercase());
    put("chunk_kib", a.chunk_kib.to_string());
    put("flush_ms", a.flush_ms.to_string());
    put("sync", a.sync.to_string());
    put("queue", a.queue.to_string());
    put("queue_mb", a.queue_mb.to_string());
    put("window_frames", a.window_frames.to_string());
    put("window_mb", a.window_mb.to_string());
    put("expect", a.expect.join(","));
    put("started_monotonic_ns", monotonic_ns().to_string());
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    put("started_unix_ns", unix.to_string());
    put("pid", std::process::id().to_string());
    put(
        "command_line",
        std::env::args().collect::<Vec<_>>().join(" "),
    );
    put(
        "clock",
        "CLOCK_MONOTONIC ns; log_time is the recorder's receive time".into(),
    );
    let mut files: Attachments = Vec::new();
    if let Some(p) = &a.policy {
        let text = String::from_utf8(read_input(p)?)
            .map_err(|_| Failure::usage(anyhow::anyhow!("{} is not UTF-8", p.display())))?;
        vigil::policy::Policy::from_toml(&text, &p.display().to_string())
            .map_err(Failure::usage)?;
        put("policy_file", p.display().to_string());
        put(
            "policy_xxh3",
            format!("{:016x}", xxhash_rust::xxh3::xxh3_64(text.as_bytes())),
        );
        files.push((
            "policy.toml".into(),
            "application/toml".into(),
            text.into_bytes(),
        ));
    }
    if let Some(p) = &a.thresholds {
        let data = read_input(p)?;
        put("thresholds_file", p.display().to_string());
        put(
            "thresholds_xxh3",
            format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&data)),
        );
        files.push(("thresholds".into(), "application/octet-stream".into(), data));
    }
    if let Some(dir) = &a.models {
        let entries = std::fs::read_dir(dir).map_err(|e| {
            Failure::usage(anyhow::anyhow!(
                "cannot read model directory {}: {e}",
                dir.display()
            ))
        })?;
        let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
        paths.sort();
        put("models_dir", dir.display().to_string());
        for p in paths {
            let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("");
            let name = p
                .file_name()
                .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
            let data = read_input(&p)?;
            match ext {
                "json" | "toml" => {
                    let media = if ext == "json" {
                        "application/json"
                    } else {
                        "application/toml"
                    };
                    files.push((format!("models/{name}"), media.into(), data));
                }
                "onnx" => put(
                    &format!("model_xxh3/{name}"),
                    format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&data)),
                ),
                _ => {}
            }
        }
    }
    for (k, v) in &a.meta {
        put(k, v.clone());
    }
    Ok((m, files))
}

/// The full service names of `--expect` specs (`<source>/<signal>[/<layer>]`).
fn expected_services(a: &Args) -> Result<Vec<String>, Failure> {
    a.expect
        .iter()
        .map(|spec| {
            let name = format!("{}/{}/{}", a.prefix, a.robot, spec.trim_matches('/'));
            parse_service_name(&name)
                .map(|_| name.clone())
                .ok_or_else(|| {
                    Failure::usage(anyhow::anyhow!(
                        "--expect {spec:?} is not <source>/<signal>[/<layer>] (e.g. base/hidden/8, shared/episode)"
                    ))
                })
        })
        .collect()
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let expect = expected_services(a)?;
    let (run_meta, attachments) = run_record(a)?;
    let clock = Arc::new(MonotonicClock);
    // The flags' ranges keep every product below u64::MAX.
    let wopts = WriterOptions {
        out: a.out.clone(),
        compression: match a.compression {
            Compression::None => None,
            Compression::Lz4 => Some(mcap::Compression::Lz4),
        },
        chunk_size: a.chunk_kib * 1024,
        rotate_bytes: a.rotate_mb.map(|m| m * 1_000_000),
        rotate_ns: a.rotate_secs.map(|s| s * 1_000_000_000),
        sync: a.sync,
    };
    let writer = LogWriter::create(wopts, meta::RUN, run_meta, attachments, monotonic_ns())?;
    let ropts = RecordOptions {
        tensors: a.tensors,
        window: a.window,
        window_frames: a.window_frames as usize,
        window_bytes: a.window_mb * 1_000_000,
        queue: a.queue as usize,
        queue_bytes: a.queue_mb * 1_000_000,
        flush_ns: a.flush_ms * 1_000_000,
        limits: Limits::default(),
        frame_clock: false,
    };
    let recorder = Recorder::spawn(writer, ropts, clock)?;

    let env = IpcEnv::from_env();
    let node = create_node("vigil-record", &env)?.node;
    let mut watch = Watch::new(&node, env.config()?, &a.prefix, Some(&a.robot), PORT_NAME);
    let register = |watch: &Watch, added: std::ops::Range<usize>| {
        for i in added {
            let info = &watch.infos[i];
            recorder.register(
                i,
                ServiceDesc {
                    name: info.name.clone(),
                    signal: info.signal,
                    source: info.source,
                    layer: info.layer,
                },
            );
        }
    };
    let added = watch.expect(&expect).map_err(anyhow::Error::from)?;
    register(&watch, added);
    let stats = (a.stats_ms > 0)
        .then(|| {
            let name = service_name(&a.prefix, &a.robot, None, Signal::Stats, None)
                .map_err(Failure::usage)?;
            Ok::<_, Failure>(SignalPublisher::<StatsHeader>::open(&node, &name, 0)?)
        })
        .transpose()?;
    let started = Instant::now();
    let until = (a.duration > 0.0).then(|| Duration::from_secs_f64(a.duration));
    // Frames of every service but `stats` (the recorder records its own counters too).
    let data_in = Cell::new(0u64);
    let mut offer = |i: usize, info: &ServiceInfo, header: &[u8], payload: &[u8]| {
        if info.signal != Signal::Stats {
            data_in.set(data_in.get() + 1);
        }
        recorder.offer(i, monotonic_ns(), header, payload)
    };
    let round_len = match a.stats_ms {
        0 => ROUND,
        ms => ROUND.min(Duration::from_millis(ms)),
    };
    let (mut interval_start, mut next_stats) = (monotonic_ns(), Instant::now());
    emit(
        &json!({"event": "recording", "out": a.out, "tensors": a.tensors.as_str(), "expected": expect.len()}),
    );
    loop {
        let added = watch.discover().map_err(anyhow::Error::from)?;
        if !added.is_empty() {
            register(&watch, added.clone());
            emit_live(
                &json!({"event": "subscribed", "services": watch.infos[added].iter().map(|i| &i.name).collect::<Vec<_>>()}),
            );
        }
        let left = until.map(|u| u.saturating_sub(started.elapsed()));
        let round = left.map_or(round_len, |l| l.min(round_len));
        let end = watch
            .round(round, &mut offer)
            .map_err(anyhow::Error::from)?;
        recorder.set_receive_errors(watch.receive_errors());
        if let Some(p) = &stats {
            if Instant::now() >= next_stats {
                let values = live_counters(recorder.counters(), data_in.get());
                publish_stats(p, &values, &mut interval_start);
                next_stats = Instant::now() + Duration::from_millis(a.stats_ms);
            }
        }
        if end == RoundEnd::Terminate || until.is_some_and(|u| started.elapsed() >= u) {
            break;
        }
    }
    // Frames already in the subscribers' buffers when the signal came are recorded too.
    watch.drain_all(&mut offer);
    recorder.set_receive_errors(watch.receive_errors());
    let summary = recorder.finish()?;
    if let Some(p) = &stats {
        let values = final_counters(&summary, data_in.get());
        publish_stats(p, &values, &mut interval_start);
    }
    let secs = started.elapsed().as_secs_f64();
    if a.json {
        emit(
            &json!({"event": "summary", "duration_s": secs, "record": summary, "lines_dropped": lines_dropped()}),
        );
    } else {
        outln!(
            "recorded {} frames ({} dropped, {} steps missing, {} rejected, {} lost to receive, \
             encode or write errors) into {} file(s), {:.1} MB in {secs:.1} s",
            summary.received,
            summary.dropped_queue,
            summary.steps_missed,
            summary.rejected,
            summary.receive_errors + summary.encode_errors + summary.lost_to_errors,
            summary.files.len(),
            summary.bytes_written as f64 / 1e6
        );
    }
    Ok(())
}

/// The counters published on `stats`, as they stand.
fn live_counters(c: &RecorderCounts, frames_in: u64) -> [(Counter, u64); 8] {
    let get = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    [
        (Counter::FramesIn, frames_in),
        (Counter::FramesOut, get(&c.flushed)),
        (Counter::Rejected, get(&c.rejected)),
        (Counter::Dropped, get(&c.dropped_queue)),
        (Counter::Triggers, get(&c.triggers)),
        (Counter::WriteErrors, get(&c.write_errors)),
        (Counter::ReceiveErrors, get(&c.receive_errors)),
        (Counter::StepsMissed, get(&c.steps_missed)),
    ]
}

/// The counters of a finished recording, published once more at exit (all of its messages
/// are in the finished file).
fn final_counters(s: &Summary, frames_in: u64) -> [(Counter, u64); 8] {
    [
        (Counter::FramesIn, frames_in),
        (Counter::FramesOut, s.written),
        (Counter::Rejected, s.rejected),
        (Counter::Dropped, s.dropped_queue),
        (Counter::Triggers, s.triggers),
        (Counter::WriteErrors, s.write_errors),
        (Counter::ReceiveErrors, s.receive_errors),
        (Counter::StepsMissed, s.steps_missed),
    ]
}

/// Publishes the recorder's counters as a `stats` frame without histograms. A failed send is
/// logged: the counters are also in the file.
fn publish_stats(
    p: &SignalPublisher<StatsHeader>,
    counters: &[(Counter, u64)],
    interval_start: &mut u64,
) {
    let now = monotonic_ns();
    let mut h = StatsHeader {
        common: ipc_schemas::Common::new(ipc_schemas::Source::None, 0, 0, 0),
        process: ProcessKind::Record.into(),
        n_histograms: 0,
        interval_start_ns: *interval_start,
        interval_end_ns: now,
        ..Default::default()
    };
    h.common.t_capture_ns = now;
    h.common.t_publish_ns = now;
    for &(counter, value) in counters {
        h.counters[counter as usize] = value;
    }
    *interval_start = now;
    if let Err(e) = p.publish(&h, &[]) {
        vigil::diag!(Level::Warn, "vigil-record", "cannot publish stats: {e}");
    }
}
