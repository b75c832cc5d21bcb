//! `vigil sidecar`: the monitors as a process (DESIGN §1–3). It subscribes to one source's
//! frames (`hidden` of the heads' layers, `k_vis`/`q_act` of the attention layer, `action`,
//! `context`) and to the robot-wide `robot_state` and `decision`, sleeps on one WaitSet over
//! their event services (or polls with `--spin`), hands every frame in place to the
//! [`Monitor`], and publishes each attempt's result on `monitor` and its M_t on
//! `attention_map` the moment the attempt is complete, or at its deadline. Once per
//! `--stats-ms` it publishes counters and latency histograms on `stats` (and appends them to
//! `--hist-log`), and cleans up dead nodes so a dead publisher is reported. Frames of a
//! publisher that `--trust` (or the Unix user) does not admit are counted and dropped
//! ([`vigil::ipc::trust`]). SIGINT/SIGTERM or
//! `--duration` end the run: open attempts are published with what they have, and a summary
//! is printed.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Args as ClapArgs;
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use hdrhistogram::serialization::V2DeflateSerializer;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use ipc_schemas::*;
use serde_json::json;
use vigil::clock::{monotonic_ns, MonotonicClock};
use vigil::diag::Level;
use vigil::ipc::discover::reap_dead_nodes;
use vigil::ipc::env::{create_node, IpcEnv};
use vigil::ipc::ports::SignalPublisher;
use vigil::ipc::tap::{open_subscriber, AnySubscriber};
use vigil::ipc::trust::{Gate, PublisherInfo, Trust, TrustRule, Untrusted};
use vigil::ipc::watch::DRAIN_MAX;
use vigil::sidecar::join::Closed;
use vigil::sidecar::latency::{Latency, STAGES};
use vigil::sidecar::models::{Models, SafeHead, ThresholdsFile};
use vigil::sidecar::monitor::{Frame, MapView, Monitor, Settings, Sink, Timing};

use super::heads::{backend_of, BackendName};
use super::{emit, millis, seconds, LiveArgs};
use crate::Failure;

/// The subscriber port name (publishers can wait for it).
pub const PORT_NAME: &str = "vigil-sidecar";

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    pub live: LiveArgs,
    /// Model directory: probe.json, safe_lstm.json or safe_mlp.json, attention.toml (each
    /// with its ONNX file), and thresholds.toml unless --thresholds names another.
    #[arg(long)]
    pub models: PathBuf,
    /// Thresholds file (TOML, schema 1, with the model_id it was calibrated for).
    #[arg(long)]
    pub thresholds: Option<PathBuf>,
    /// Which SAFE head scores.
    #[arg(long, value_enum, default_value = "lstm")]
    pub safe: SafeHead,
    /// Runtime for the heads.
    #[arg(long, value_enum, default_value = "tract")]
    pub backend: BackendName,
    /// ONNX Runtime shared library (for --backend onnxruntime; default: $ORT_DYLIB_PATH).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// An attempt's deadline after its first frame, ms (default: the control period of the
    /// source's latest action chunk; 100 ms before the first).
    #[arg(long, value_parser = millis())]
    pub deadline_ms: Option<u64>,
    /// `robot_state` matches a step within this many ms of its capture time.
    #[arg(long, default_value_t = 50, value_parser = millis())]
    pub robot_tolerance_ms: u64,
    /// Attempts open at once (the oldest is published early when a new one needs its slot).
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u16).range(1..=256))]
    pub slots: u16,
    #[command(flatten)]
    pub limits: LimitArgs,
    /// Accept SIGNAL only from the iceoryx2 node named NODE (repeatable; `*=NODE` for every
    /// signal without rules of its own). Without rules, any node of this Unix user is
    /// accepted; a publisher running as another user never is. Frames of a refused publisher
    /// are counted (`untrusted_publisher`) and the publisher is logged once.
    #[arg(long = "trust", value_name = "SIGNAL=NODE")]
    pub trust: Vec<TrustRule>,
    /// Poll the subscribers instead of sleeping on the WaitSet (burns a core; for a core
    /// dedicated to vigil).
    #[arg(long)]
    pub spin: bool,
    /// Publish counters and latency histograms on `stats` every this many ms (0: never).
    #[arg(long, default_value_t = 1000, value_parser = millis())]
    pub stats_ms: u64,
    /// Append each stats interval's latency histograms to this HdrHistogram interval log.
    #[arg(long)]
    pub hist_log: Option<PathBuf>,
    /// Stop after this many seconds (0: run until SIGINT or SIGTERM).
    #[arg(long, default_value = "0", value_parser = seconds)]
    pub duration: f64,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Frame limits (DESIGN §2): a frame above one is rejected; the per-attempt buffers are sized
/// from them at start-up (memory grows with --slots × --max-vis × --max-head-dim).
#[derive(ClapArgs, Debug)]
pub struct LimitArgs {
    /// Most visual tokens in `k_vis` [default: 1024].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub max_vis: Option<u32>,
    /// Largest attention head_dim [default: 256].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub max_head_dim: Option<u32>,
    /// Most emitting queries in `q_act` [default: 64].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub max_act: Option<u32>,
    /// Longest action chunk [default: 64].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub max_chunk: Option<u32>,
    /// Largest hidden-state width D [default: 8192].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub max_dim: Option<u32>,
}

impl LimitArgs {
    fn apply(&self, l: &mut ipc_schemas::validate::Limits) {
        for (flag, limit) in [
            (self.max_vis, &mut l.max_vis),
            (self.max_head_dim, &mut l.max_head_dim),
            (self.max_act, &mut l.max_act),
            (self.max_chunk, &mut l.max_chunk),
            (self.max_dim, &mut l.max_dim),
        ] {
            if let Some(v) = flag {
                *limit = v;
            }
        }
    }
}

/// Longest sleep between rounds: latched `context` arrives without a notification, and the
/// dead-node check runs between rounds.
const ROUND: Duration = Duration::from_millis(50);

/// How often dead nodes are looked for (at most), and the histogram interval without stats.
const HOUSEKEEPING: Duration = Duration::from_secs(1);

/// One input service.
struct Input {
    signal: Signal,
    sub: Box<dyn AnySubscriber>,
}

/// The trust policy and the publishers it refused.
struct Keeper {
    trust: Trust,
    config: Config,
    refused: Vec<serde_json::Value>,
}

impl Keeper {
    /// Hands `i`'s pending frames from trusted publishers to the monitor; returns how many
    /// were received.
    fn receive(
        &mut self,
        i: &Input,
        gate: &mut Gate,
        monitor: &mut Monitor<MonotonicClock>,
        out: &mut Out,
    ) -> Result<usize, vigil::ipc::ReceiveError> {
        let (signal, sub) = (i.signal, &*i.sub);
        let (trust, config, refused) = (&self.trust, &self.config, &mut self.refused);
        i.sub.drain_from(DRAIN_MAX, &mut |origin, h, p| {
            let mut log = |info: Option<&PublisherInfo>, v: &Result<(), Untrusted>| {
                let event = json!({
                    "event": if v.is_ok() { "publisher" } else { "publisher_untrusted" },
                    "service": sub.service(),
                    "publisher": info,
                    "why": v.as_ref().err().map(ToString::to_string),
                });
                if let Err(e) = v {
                    vigil::diag!(
                        Level::Warn,
                        "vigil-sidecar",
                        "refused the publisher of {}: {e}",
                        sub.service()
                    );
                    refused.push(event.clone());
                }
                emit(&event);
            };
            if gate.admit(origin, signal, (trust, config), sub, &mut log) {
                dispatch(monitor, out, signal, h, p);
            } else {
                monitor.counters.reject("untrusted_publisher");
            }
        })
    }
}

/// Publishes results and keeps the latencies.
struct Out {
    monitor: SignalPublisher<MonitorHeader>,
    map: SignalPublisher<AttentionMapHeader>,
    latency: Latency,
    send_errors: u64,
    published: u64,
}

impl Sink for Out {
    fn result(&mut self, r: &MonitorHeader, map: Option<MapView<'_>>, _: Closed, t: Timing) {
        let mut h = *r;
        h.common.t_publish_ns = monotonic_ns();
        if let Err(e) = self.monitor.send(&h, &[]) {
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
    fn send_error(&mut self, e: &dyn std::fmt::Display) {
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
        let sent = self.map.send_with(&h, len * 4, |buf| {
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

fn service(a: &Args, signal: Signal, layer: Option<u32>) -> Result<String, Failure> {
    let source = (signal.scope() == Scope::PerSource).then_some(a.live.source);
    service_name(&a.live.prefix, &a.live.robot, source, signal, layer).map_err(Failure::usage)
}

/// The services the models need, each once.
fn inputs(a: &Args, m: &Models) -> Result<Vec<(Signal, String)>, Failure> {
    let mut want: Vec<(Signal, Option<u32>)> = Vec::new();
    if let Some(p) = &m.probe {
        want.push((Signal::Hidden, Some(p.layer)));
    }
    if let Some((s, _)) = &m.safe {
        want.push((Signal::Hidden, Some(s.layer)));
    }
    if let Some(att) = &m.attention {
        want.push((Signal::KVis, Some(att.layer)));
        want.push((Signal::QAct, Some(att.layer)));
    }
    want.extend([
        (Signal::Action, None),
        (Signal::Context, None),
        (Signal::RobotState, None),
        (Signal::Decision, None),
    ]);
    want.dedup();
    want.into_iter()
        .map(|(s, l)| Ok((s, service(a, s, l)?)))
        .collect()
}

fn header<H: bytemuck::Pod>(bytes: &[u8]) -> Option<H> {
    bytemuck::try_pod_read_unaligned(bytes).ok()
}

/// Hands one received frame to the monitor.
fn dispatch(m: &mut Monitor<MonotonicClock>, out: &mut Out, signal: Signal, h: &[u8], p: &[u8]) {
    // Header sizes come from the port's own type, so a failed read cannot happen; it is
    // still not trusted.
    macro_rules! go {
        ($H:ty, $v:ident) => {
            match header::<$H>(h) {
                Some(x) => m.frame(Frame::$v(&x, p), out),
                None => m.counters.reject("header_size"),
            }
        };
    }
    match signal {
        Signal::Hidden => go!(HiddenHeader, Hidden),
        Signal::KVis => go!(KVisHeader, KVis),
        Signal::QAct => go!(QActHeader, QAct),
        Signal::Action => go!(ActionHeader, Action),
        Signal::Context => go!(ContextHeader, Context),
        Signal::RobotState => go!(RobotStateHeader, RobotState),
        Signal::Decision => go!(DecisionHeader, Decision),
        _ => m.counters.unused += 1,
    }
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let backend = backend_of(a.backend, a.ort_lib.as_deref())?;
    let models =
        Models::load(&a.models, &backend, a.live.source, a.safe).map_err(Failure::usage)?;
    let th_path = a
        .thresholds
        .clone()
        .unwrap_or_else(|| a.models.join("thresholds.toml"));
    let th = ThresholdsFile::load(&th_path, &models).map_err(Failure::usage)?;
    let names = inputs(a, &models)?;
    let mut settings = Settings {
        slots: usize::from(a.slots),
        deadline_ns: a.deadline_ms.map(|ms| ms * 1_000_000),
        robot_tolerance_ns: a.robot_tolerance_ms * 1_000_000,
        ..Settings::default()
    };
    a.limits.apply(&mut settings.limits);
    let map_bytes = settings.limits.max_vis as usize * 4;
    let describe = json!({
        "event": "sidecar",
        "models": a.models,
        "thresholds": th_path,
        "thresholds_version": th.thresholds.version,
        "backend": backend.name(),
        "probe": models.probe.as_ref().map(|p| p.layer),
        "safe": models.safe.as_ref().map(|(s, _)| s.layer),
        "attention": models.attention.map(|x| json!({"layer": x.layer, "head": x.head})),
        "inputs": names.iter().map(|(_, n)| n.clone()).collect::<Vec<_>>(),
    });
    let mut monitor = Monitor::new(models, th.thresholds, settings, MonotonicClock);

    let env = IpcEnv::from_env();
    let config = env.config()?;
    let node = create_node("vigil-sidecar", &env)?.node;
    let mut keeper = Keeper {
        trust: Trust::new(a.trust.clone()),
        config: config.clone(),
        refused: Vec::new(),
    };
    let mut inputs = Vec::with_capacity(names.len());
    for (signal, name) in &names {
        inputs.push(Input {
            signal: *signal,
            sub: open_subscriber(&node, *signal, name, PORT_NAME)?,
        });
    }
    let mut out = Out {
        monitor: SignalPublisher::open(&node, &service(a, Signal::Monitor, None)?, 0)?,
        map: SignalPublisher::open(&node, &service(a, Signal::AttentionMap, None)?, map_bytes)?,
        latency: Latency::default(),
        send_errors: 0,
        published: 0,
    };
    let stats = (a.stats_ms > 0)
        .then(|| {
            SignalPublisher::<StatsHeader>::open(&node, &service(a, Signal::Stats, None)?, 64 << 10)
                .map_err(Failure::from)
        })
        .transpose()?;
    let mut hist_file = match &a.hist_log {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p)
                .map_err(|e| Failure::usage(anyhow::anyhow!("{}: {e}", p.display())))?,
        )),
        None => None,
    };
    let mut serializer = V2DeflateSerializer::new();
    // Interval start times in the log count from here (its base time, in wall-clock terms).
    let (started_wall, epoch_ns) = (std::time::SystemTime::now(), monotonic_ns());
    let mut hist_log = match hist_file.as_mut() {
        Some(f) => Some(
            IntervalLogWriterBuilder::new()
                .add_comment("vigil sidecar latency stages (ns)")
                .with_start_time(started_wall)
                .with_base_time(started_wall)
                .with_max_value_divisor(1.0)
                .begin_log_with(f, &mut serializer)
                .map_err(|e| anyhow::anyhow!("cannot write the histogram log: {e}"))?,
        ),
        None => None,
    };
    emit(&describe);

    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(anyhow::Error::from)?;
    let mut guards = Vec::with_capacity(inputs.len());
    for i in &inputs {
        guards.push(
            waitset
                .attach_notification(i.sub.listener())
                .map_err(anyhow::Error::from)?,
        );
    }

    let started = Instant::now();
    let until = (a.duration > 0.0).then(|| Duration::from_secs_f64(a.duration));
    // One interval per stats period (per HOUSEKEEPING without stats); dead nodes are reaped
    // at least every HOUSEKEEPING.
    let every = match a.stats_ms {
        0 => HOUSEKEEPING,
        ms => Duration::from_millis(ms),
    };
    let (mut next_interval, mut interval_start) = (Instant::now() + every, monotonic_ns());
    let mut next_reap = Instant::now() + HOUSEKEEPING.min(every);
    let mut stats_buf = Vec::with_capacity(64 << 10);
    let mut receive_errors = 0u64;
    // Deaths seen per input (the guards borrow the inputs, so this lives beside them).
    let mut dead = vec![0u64; inputs.len()];
    let mut gates = vec![Gate::default(); inputs.len()];
    let mut terminated = false;
    loop {
        let now = Instant::now();
        if until.is_some_and(|u| started.elapsed() >= u) {
            break;
        }
        let mut timeout = ROUND
            .min(next_interval.saturating_duration_since(now))
            .min(next_reap.saturating_duration_since(now));
        if let Some(d) = monitor.next_deadline() {
            timeout = timeout.min(Duration::from_nanos(d.saturating_sub(monotonic_ns())));
        }
        if let Some(u) = until {
            timeout = timeout.min(u.saturating_sub(started.elapsed()));
        }
        let mut take = |k: usize, monitor: &mut Monitor<MonotonicClock>, out: &mut Out| {
            let i = &inputs[k];
            let w = i.sub.drain_events();
            if w.dead > 0 {
                dead[k] += w.dead;
                vigil::diag!(
                    Level::Warn,
                    "vigil-sidecar",
                    "the publisher of {} died",
                    i.sub.service()
                );
                emit(&json!({"event": "publisher_dead", "service": i.sub.service()}));
            }
            if let Err(e) = i.sub.update_connections() {
                receive_errors += 1;
                vigil::diag!(Level::Warn, "vigil-sidecar", "{e}");
            }
            if let Err(e) = keeper.receive(i, &mut gates[k], monitor, out) {
                receive_errors += 1;
                vigil::diag!(Level::Warn, "vigil-sidecar", "{e}");
            }
        };
        if a.spin {
            for k in 0..inputs.len() {
                take(k, &mut monitor, &mut out);
            }
            if node.wait(Duration::ZERO).is_err() {
                terminated = true;
            }
        } else {
            let result = waitset.wait_and_process_once_with_timeout(
                |id| {
                    for (k, g) in guards.iter().enumerate() {
                        if id.has_event_from(g) {
                            take(k, &mut monitor, &mut out);
                        }
                    }
                    CallbackProgression::Continue
                },
                timeout,
            );
            match result {
                Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => {
                    terminated = true
                }
                Ok(_) => {}
                Err(e) => return Err(anyhow::Error::from(e).into()),
            }
            // Latched context comes without a notification.
            let context = inputs.iter().position(|i| i.signal == Signal::Context);
            if let Some(k) = context {
                take(k, &mut monitor, &mut out);
            }
        }
        monitor.poll(&mut out);
        if terminated {
            break;
        }
        if Instant::now() >= next_reap {
            // Scheduled from now, not from the last deadline: a slow round never piles them up.
            next_reap = Instant::now() + HOUSEKEEPING.min(every);
            let _ = reap_dead_nodes(&config);
        }
        if Instant::now() >= next_interval {
            next_interval = Instant::now() + every;
            let end = monotonic_ns();
            if let Some(p) = &stats {
                stats_buf.clear();
                let n = out.latency.stats_payload(&mut stats_buf);
                let h = stats_header(&monitor, &out, n, interval_start, end, receive_errors);
                if let Err(e) = p.send(&h, &stats_buf) {
                    out.send_error(&e);
                }
            }
            if let Some(log) = hist_log.as_mut() {
                write_intervals(log, &out.latency, (interval_start, end), epoch_ns);
            }
            out.latency.end_interval();
            interval_start = end;
        }
    }
    // What arrived before the end is judged with what it has.
    for (i, gate) in inputs.iter().zip(&mut gates) {
        let _ = keeper.receive(i, gate, &mut monitor, &mut out);
    }
    monitor.flush(&mut out);
    let end = monotonic_ns();
    if let Some(log) = hist_log.as_mut() {
        write_intervals(log, &out.latency, (interval_start, end), epoch_ns);
    }
    out.latency.end_interval();
    drop(hist_log);
    if let Some(f) = hist_file.as_mut() {
        use std::io::Write;
        f.flush()
            .map_err(|e| anyhow::anyhow!("histogram log: {e}"))?;
    }
    let summary = json!({
        "event": "summary",
        "terminated": terminated,
        "seconds": started.elapsed().as_secs_f64(),
        "published": out.published,
        "send_errors": out.send_errors,
        "receive_errors": receive_errors,
        "counters": monitor.counters,
        "join": monitor.join_counters(),
        "dead_publishers": inputs.iter().zip(&dead).filter(|(_, d)| **d > 0).map(|(i, _)| i.sub.service().to_string()).collect::<Vec<_>>(),
        "untrusted_publishers": keeper.refused,
        "latency": out.latency.summary(),
    });
    if a.json {
        emit(&summary);
    } else {
        vigil::diag!(Level::Info, "vigil-sidecar", "{summary}");
    }
    Ok(())
}

fn stats_header(
    m: &Monitor<MonotonicClock>,
    out: &Out,
    n_histograms: u32,
    start: u64,
    end: u64,
    receive_errors: u64,
) -> StatsHeader {
    let mut h = StatsHeader {
        common: Common::new(Source::None, 0, 0, 0),
        process: ProcessKind::Sidecar.into(),
        n_histograms,
        interval_start_ns: start,
        interval_end_ns: end,
        ..Default::default()
    };
    (h.common.t_capture_ns, h.common.t_publish_ns) = (end, end);
    let (c, j) = (m.counters, m.join_counters());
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

fn write_intervals<W: std::io::Write>(
    log: &mut IntervalLog<'_, '_, W>,
    latency: &Latency,
    (start_ns, end_ns): (u64, u64),
    epoch_ns: u64,
) {
    for (i, (_, name)) in STAGES.iter().enumerate() {
        let Some(h) = latency.interval(i).filter(|h| !h.is_empty()) else {
            continue;
        };
        let start = Duration::from_nanos(start_ns.saturating_sub(epoch_ns));
        let len = Duration::from_nanos(end_ns.saturating_sub(start_ns));
        if let Err(e) = log.write_histogram(h, start, len, Tag::new(name)) {
            vigil::diag!(Level::Warn, "vigil-sidecar", "histogram log: {e}");
        }
    }
}

type IntervalLog<'a, 'b, W> =
    hdrhistogram::serialization::interval_log::IntervalLogWriter<'a, 'b, W, V2DeflateSerializer>;
