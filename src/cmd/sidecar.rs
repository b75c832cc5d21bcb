//! `vigil sidecar`: the monitors as a process (DESIGN §1–3). It subscribes to one source's
//! frames (`hidden` of the heads' layers, `k_vis`/`q_act` of the attention layer, `action`,
//! `context`) and to the robot-wide `robot_state` and `decision`, sleeps on one WaitSet over
//! their event services (or polls with `--spin`), hands every frame in place to the
//! [`Monitor`], and publishes each attempt's result on `monitor` and its M_t on
//! `attention_map` the moment the attempt is complete, or at its deadline. Once per
//! `--stats-ms` it publishes counters and latency histograms on `stats` (and appends them to
//! `--hist-log`), and cleans up dead nodes so a dead publisher is reported. Each source with
//! models (`--models` for `--source`, `--strong-models` for the stronger one) is a lane of its
//! own (`lane`); a source without models is watched on its `action` and reported, not scored. Frames of a
//! publisher that `--trust` (or the Unix user) does not admit are counted and dropped
//! ([`vigil::ipc::trust`]). SIGINT/SIGTERM or
//! `--duration` end the run: open attempts are published with what they have, and a summary
//! is printed.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Args as ClapArgs;
use hdrhistogram::serialization::interval_log::IntervalLogWriterBuilder;
use hdrhistogram::serialization::V2DeflateSerializer;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use ipc_schemas::*;
use serde_json::json;
use vigil::clock::{monotonic_ns, MonotonicClock};
use vigil::diag::Level;
use vigil::heads::Backend;
use vigil::ipc::discover::reap_dead_nodes;
use vigil::ipc::env::{create_node, IpcEnv};
use vigil::ipc::ports::SignalPublisher;
use vigil::ipc::shutdown;
use vigil::ipc::tap::open_subscriber;
use vigil::ipc::trust::{Gate, Trust, TrustRule};
use vigil::ipc::watch::DRAIN_MAX;
use vigil::sidecar::latency::Latency;
use vigil::sidecar::models::{Models, SafeHead, ThresholdsFile};
use vigil::sidecar::monitor::{Monitor, Settings};

mod lane;
use lane::{stats_header, write_intervals, Input, Keeper, Lane, Out, Route, Sources};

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
    /// Model directory for the stronger model's frames (source `strong`), judged beside the
    /// base VLA's in a lane of their own. Without it, strong frames are counted and reported
    /// (`source_unmodelled`), never scored. Only with `--source base`.
    #[arg(long)]
    pub strong_models: Option<PathBuf>,
    /// Thresholds file for --strong-models (default: its thresholds.toml).
    #[arg(long, requires = "strong_models")]
    pub strong_thresholds: Option<PathBuf>,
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

fn service(
    a: &Args,
    source: Source,
    signal: Signal,
    layer: Option<u32>,
) -> Result<String, Failure> {
    let source = (signal.scope() == Scope::PerSource).then_some(source);
    service_name(&a.live.prefix, &a.live.robot, source, signal, layer).map_err(Failure::usage)
}

/// The services a lane's models need, each once.
fn lane_inputs(m: &Models) -> Vec<(Signal, Option<u32>)> {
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
    want.extend([(Signal::Action, None), (Signal::Context, None)]);
    want.dedup();
    want
}

/// A lane's models and thresholds, loaded and checked against each other.
fn load_lane(
    dir: &std::path::Path,
    thresholds: Option<&std::path::Path>,
    (source, a, backend): (Source, &Args, &Backend),
) -> Result<(Models, ThresholdsFile, PathBuf), Failure> {
    let models = Models::load(dir, backend, source, a.safe).map_err(Failure::usage)?;
    let path = thresholds.map_or_else(|| dir.join("thresholds.toml"), PathBuf::from);
    let th = ThresholdsFile::load(&path, &models).map_err(Failure::usage)?;
    Ok((models, th, path))
}

fn describe_lane(
    dir: &std::path::Path,
    th: &ThresholdsFile,
    path: &std::path::Path,
    m: &Models,
) -> serde_json::Value {
    json!({
        "models": dir,
        "thresholds": path,
        "thresholds_version": th.thresholds.version,
        "probe": m.probe.as_ref().map(|p| p.layer),
        "safe": m.safe.as_ref().map(|(s, _)| s.layer),
        "attention": m.attention.map(|x| json!({"layer": x.layer, "head": x.head})),
    })
}

/// What one lane did, for the summary.
fn lane_summary(l: &Lane) -> serde_json::Value {
    let notes: serde_json::Map<String, serde_json::Value> = l
        .monitor
        .counters
        .faults
        .notes()
        .map(|(kind, _, note)| (kind.to_string(), json!(note.to_string())))
        .collect();
    json!({
        "source": l.source.as_str(),
        "published": l.out.published,
        "send_errors": l.out.send_errors,
        "counters": l.monitor.counters,
        "fault_reasons": notes,
        "join": l.monitor.join_counters(),
        "latency": l.out.latency.summary(),
    })
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let backend = backend_of(a.backend, a.ort_lib.as_deref())?;
    let primary = a.live.source;
    if a.strong_models.is_some() && primary != Source::Base {
        return Err(Failure::usage(anyhow::anyhow!(
            "--strong-models is for a base sidecar: with --source strong, --models already are the strong model's"
        )));
    }
    let mut loaded = vec![(
        primary,
        a.models.clone(),
        load_lane(&a.models, a.thresholds.as_deref(), (primary, a, &backend))?,
    )];
    if let Some(dir) = &a.strong_models {
        let lane = load_lane(
            dir,
            a.strong_thresholds.as_deref(),
            (Source::Strong, a, &backend),
        )?;
        loaded.push((Source::Strong, dir.clone(), lane));
    }
    let mut settings = Settings {
        slots: usize::from(a.slots),
        deadline_ns: a.deadline_ms.map(|ms| ms * 1_000_000),
        robot_tolerance_ns: a.robot_tolerance_ms * 1_000_000,
        ..Settings::default()
    };
    a.limits.apply(&mut settings.limits);
    let map_bytes = settings.limits.max_vis as usize * 4;
    // Each lane's services, then the robot-wide ones once, then the action of a source
    // without models (watched, so its frames are reported rather than ignored).
    let mut names: Vec<(Signal, String, Route)> = Vec::new();
    for (n, (source, _, (models, _, _))) in loaded.iter().enumerate() {
        for (signal, layer) in lane_inputs(models) {
            names.push((signal, service(a, *source, signal, layer)?, Route::Lane(n)));
        }
    }
    for signal in [Signal::RobotState, Signal::Decision] {
        names.push((signal, service(a, primary, signal, None)?, Route::All));
    }
    for source in [Source::Base, Source::Strong] {
        if !loaded.iter().any(|l| l.0 == source) {
            let name = service(a, source, Signal::Action, None)?;
            names.push((Signal::Action, name, Route::Unmodelled(source)));
        }
    }
    let (_, dir0, (models0, th0, path0)) = &loaded[0];
    let mut describe = describe_lane(dir0, th0, path0, models0);
    describe["event"] = json!("sidecar");
    describe["source"] = json!(primary.as_str());
    describe["backend"] = json!(backend.name());
    describe["inputs"] = json!(names.iter().map(|(_, n, _)| n.clone()).collect::<Vec<_>>());
    if let Some((_, dir, (m, th, path))) = loaded.get(1) {
        describe["strong"] = describe_lane(dir, th, path, m);
    }

    let env = IpcEnv::from_env();
    let config = env.config()?;
    let node = create_node("vigil-sidecar", &env)?.node;
    let mut keeper = Keeper {
        trust: Trust::new(a.trust.clone()),
        config: config.clone(),
        refused: Vec::new(),
    };
    let mut inputs = Vec::with_capacity(names.len());
    for (signal, name, route) in &names {
        inputs.push(Input {
            signal: *signal,
            sub: open_subscriber(&node, *signal, name, PORT_NAME)?,
            route: *route,
        });
    }
    let mut lanes = Vec::with_capacity(loaded.len());
    for (source, _, (models, th, _)) in loaded {
        let out = Out {
            monitor: SignalPublisher::open(&node, &service(a, source, Signal::Monitor, None)?, 0)?,
            map: SignalPublisher::open(
                &node,
                &service(a, source, Signal::AttentionMap, None)?,
                map_bytes,
            )?,
            latency: Latency::default(),
            send_errors: 0,
            published: 0,
        };
        let monitor = Monitor::new(models, th.thresholds, settings, MonotonicClock);
        lanes.push(Lane {
            source,
            monitor,
            out,
            logged: Vec::with_capacity(64),
        });
    }
    let mut sources = Sources {
        lanes,
        unmodelled: [0; 3],
    };
    let stats = (a.stats_ms > 0)
        .then(|| {
            let name = service(a, primary, Signal::Stats, None)?;
            SignalPublisher::<StatsHeader>::open(&node, &name, 64 << 10).map_err(Failure::from)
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
    let _wake = shutdown::attach(&waitset).map_err(anyhow::Error::from)?;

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
    // What the VLA's frames are judged with (the step's robot state, the episode's context,
    // the router's decisions) is drained before any VLA frame of the same wake-up, so what was
    // published before a frame is there when the frame is judged. Latched context also
    // arrives without a notification, so these are drained every round.
    let side: Vec<usize> = (0..inputs.len())
        .filter(|&k| {
            matches!(
                inputs[k].signal,
                Signal::Context | Signal::RobotState | Signal::Decision
            )
        })
        .collect();
    let vla: Vec<usize> = (0..inputs.len()).filter(|k| !side.contains(k)).collect();
    let mut triggered = vec![false; inputs.len()];
    let mut terminated = false;
    loop {
        let now = Instant::now();
        if until.is_some_and(|u| started.elapsed() >= u) {
            break;
        }
        let mut timeout = ROUND
            .min(next_interval.saturating_duration_since(now))
            .min(next_reap.saturating_duration_since(now));
        if let Some(d) = sources.next_deadline() {
            timeout = timeout.min(Duration::from_nanos(d.saturating_sub(monotonic_ns())));
        }
        if let Some(u) = until {
            timeout = timeout.min(u.saturating_sub(started.elapsed()));
        }
        triggered.fill(a.spin);
        if !a.spin {
            let result = waitset.wait_and_process_once_with_timeout(
                |id| {
                    for (k, g) in guards.iter().enumerate() {
                        triggered[k] |= id.has_event_from(g);
                    }
                    CallbackProgression::Continue
                },
                timeout,
            );
            match result {
                Ok(WaitSetRunResult::TerminationRequest) => terminated = true,
                // Any signal interrupts the wait (SIGCONT too): only the latch ends the run.
                Ok(_) => {}
                Err(e) => return Err(anyhow::Error::from(e).into()),
            }
        }
        for (k, i) in inputs.iter().enumerate().filter(|(k, _)| triggered[*k]) {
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
        }
        // The VLA's services are read one frame each in turn, so the parts of one step are
        // filed together (a service drained ahead would open the next steps' attempts while
        // this one's other parts still wait in their queues), with what they are judged by
        // drained before each turn. Bounded, so a publisher faster than the sidecar cannot
        // keep it here.
        for _ in 0..DRAIN_MAX {
            for &k in &side {
                keeper
                    .receive(&inputs[k], &mut gates[k], &mut sources, DRAIN_MAX)
                    .unwrap_or_else(|e| receive_failed(&mut receive_errors, &e));
            }
            let mut pulled = 0;
            for &k in &vla {
                pulled += keeper
                    .receive(&inputs[k], &mut gates[k], &mut sources, 1)
                    .unwrap_or_else(|e| receive_failed(&mut receive_errors, &e));
            }
            if pulled == 0 {
                break;
            }
        }
        terminated |= shutdown::requested();
        sources.poll();
        for lane in &mut sources.lanes {
            lane.log_faults();
        }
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
            for lane in &mut sources.lanes {
                if let Some(p) = &stats {
                    stats_buf.clear();
                    let n = lane.out.latency.stats_payload(&mut stats_buf);
                    let h = stats_header(lane, n, interval_start, end, receive_errors);
                    if let Err(e) = p.publish(&h, &stats_buf) {
                        lane.out.send_error(&e);
                    }
                }
                if let Some(log) = hist_log.as_mut() {
                    let at = (interval_start, end);
                    write_intervals(log, (&lane.out.latency, tag(lane, primary)), at, epoch_ns);
                }
                lane.out.latency.end_interval();
            }
            interval_start = end;
        }
    }
    // What arrived before the end is judged with what it has.
    for (i, gate) in inputs.iter().zip(&mut gates) {
        let _ = keeper.receive(i, gate, &mut sources, DRAIN_MAX);
    }
    sources.flush();
    for lane in &mut sources.lanes {
        lane.log_faults();
    }
    let end = monotonic_ns();
    for lane in &mut sources.lanes {
        if let Some(log) = hist_log.as_mut() {
            let at = (interval_start, end);
            write_intervals(log, (&lane.out.latency, tag(lane, primary)), at, epoch_ns);
        }
        lane.out.latency.end_interval();
    }
    drop(hist_log);
    if let Some(f) = hist_file.as_mut() {
        use std::io::Write;
        f.flush()
            .map_err(|e| anyhow::anyhow!("histogram log: {e}"))?;
    }
    // The first lane's figures at the top (the source the sidecar was started for), every
    // lane's under `lanes`.
    let mut summary = lane_summary(&sources.lanes[0]);
    summary["event"] = json!("summary");
    summary["terminated"] = json!(terminated);
    summary["seconds"] = json!(started.elapsed().as_secs_f64());
    summary["receive_errors"] = json!(receive_errors);
    summary["dead_publishers"] = json!(inputs
        .iter()
        .zip(&dead)
        .filter(|(_, d)| **d > 0)
        .map(|(i, _)| i.sub.service().to_string())
        .collect::<Vec<_>>());
    summary["untrusted_publishers"] = json!(keeper.refused);
    summary["lanes"] = json!(sources.lanes.iter().map(lane_summary).collect::<Vec<_>>());
    summary["unmodelled"] = json!({
        "base": sources.unmodelled[Source::Base as usize],
        "strong": sources.unmodelled[Source::Strong as usize],
    });
    if a.json {
        emit(&summary);
    } else {
        vigil::diag!(Level::Info, "vigil-sidecar", "{summary}");
    }
    Ok(())
}

/// Counts and logs a failed receive; nothing was received.
fn receive_failed(errors: &mut u64, e: &vigil::ipc::ReceiveError) -> usize {
    *errors += 1;
    vigil::diag!(Level::Warn, "vigil-sidecar", "{e}");
    0
}

/// The interval-log tag prefix of a lane: none for the sidecar's own source, the source's
/// name for the other (`strong_critical_path`).
fn tag(lane: &Lane, primary: Source) -> &'static str {
    match lane.source {
        s if s == primary => "",
        Source::Strong => "strong_",
        _ => "base_",
    }
}
