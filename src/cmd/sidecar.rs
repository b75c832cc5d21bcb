//! `vigil sidecar`: the monitors as a process (docs/MONITORS.md). It subscribes to one source's
//! frames (`hidden` of the heads' layers, `k_vis`/`q_act` of the attention layer, `action`,
//! `context`) and to the robot-wide `robot_state` and `decision`, sleeps on one WaitSet over their
//! event services (or polls with `--spin`), hands every frame in place to the [`Monitor`], and
//! publishes each attempt's result on `monitor` and its M_t on `attention_map` the moment the
//! attempt is complete, or at its deadline. Once per `--stats-ms` it publishes counters and latency
//! histograms on `stats` (and appends them to `--hist-log`), and cleans up dead nodes so a dead
//! publisher is reported. Each source with models (`--models` for `--source`, `--strong-models` for
//! the stronger one) is a lane of its own (`lane`); a source without models is watched on its
//! `action` and reported, not scored. Frames of a publisher that `--trust` (or the Unix user) does
//! not admit are counted and dropped ([`vigil::ipc::trust`]). SIGINT/SIGTERM or `--duration` end
//! the run: open attempts are published with what they have, and a summary is printed.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Args as ClapArgs;
use hdrhistogram::serialization::interval_log::IntervalLogWriterBuilder;
use hdrhistogram::serialization::V2DeflateSerializer;
use ipc_schemas::*;
use serde_json::json;
use vigil::clock::{monotonic_ns, MonotonicClock};
use vigil::diag::Level;
use vigil::ipc::env::{create_node, IpcEnv};
use vigil::ipc::ports::SignalPublisher;
use vigil::ipc::station::{Handler, InputSpec, LoopEnd, LoopOptions, Order, Station};
use vigil::ipc::trust::TrustRule;
use vigil::latency::Latency;
use vigil::sidecar::monitor::Monitor;

mod judge;
mod lane;

pub use judge::{JudgeArgs, Loaded};
use lane::{stats_header, Dispatch, IntervalLog, Lane, Out, Route};

use super::{emit, emit_live, lines_dropped, millis, seconds, LiveArgs};
use crate::Failure;

/// The subscriber port name (publishers can wait for it).
pub const PORT_NAME: &str = "vigil-sidecar";

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    pub live: LiveArgs,
    #[command(flatten)]
    pub judge: JudgeArgs,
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
    let backend = a.judge.backend()?;
    let primary = a.live.source;
    let loaded = a.judge.load(primary, &backend)?;
    let settings = a.judge.settings();
    let map_bytes = settings.limits.max_vis as usize * 4;
    // Each lane's services, then the robot-wide ones once, then the action of a source
    // without models (watched, so its frames are reported rather than ignored).
    let mut names: Vec<(Signal, String, Route)> = Vec::new();
    for (n, l) in loaded.iter().enumerate() {
        for (signal, layer) in l.models.inputs() {
            names.push((
                signal,
                a.live.at.service(Some(l.source), signal, layer)?,
                Route::Lane(n),
            ));
        }
    }
    for signal in [Signal::RobotState, Signal::Decision] {
        names.push((
            signal,
            a.live.at.service(Some(primary), signal, None)?,
            Route::All,
        ));
    }
    for source in [Source::Base, Source::Strong] {
        if !loaded.iter().any(|l| l.source == source) {
            let name = a.live.at.service(Some(source), Signal::Action, None)?;
            names.push((Signal::Action, name, Route::Unmodelled(source)));
        }
    }
    let mut describe = loaded[0].describe();
    describe["event"] = json!("sidecar");
    describe["source"] = json!(primary.as_str());
    describe["backend"] = json!(backend.name());
    describe["inputs"] = json!(names.iter().map(|(_, n, _)| n.clone()).collect::<Vec<_>>());
    if let Some(strong) = loaded.get(1) {
        describe["strong"] = strong.describe();
    }

    let env = IpcEnv::from_env();
    let node = create_node("vigil-sidecar", &env)?.node;
    let specs: Vec<InputSpec> = names
        .iter()
        .map(|(signal, name, _)| InputSpec {
            signal: *signal,
            service: name.clone(),
            // What the VLA's frames are judged with is drained before them. An attempt waits
            // for its context (one per episode: it wakes the loop), for the robot state that
            // passes its capture time (a controller reports at 100–1000 Hz) and for the
            // router's decision on the step before (which SAFE state it is scored from);
            // those two wake the loop only while something waits for them.
            order: match signal {
                Signal::Context => Order::Side,
                Signal::RobotState | Signal::Decision => Order::Awaited,
                _ => Order::Stream,
            },
        })
        .collect();
    let mut station = Station::open(&node, &specs, PORT_NAME, ("vigil-sidecar", a.trust.clone()))
        .map_err(anyhow::Error::from)?;
    let mut lanes = Vec::with_capacity(loaded.len());
    for Loaded {
        source,
        models,
        thresholds: th,
        ..
    } in loaded
    {
        let out = Out {
            monitor: SignalPublisher::open(
                &node,
                &a.live.at.service(Some(source), Signal::Monitor, None)?,
                0,
            )?,
            map: SignalPublisher::open(
                &node,
                &a.live
                    .at
                    .service(Some(source), Signal::AttentionMap, None)?,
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
    let stats = (a.stats_ms > 0)
        .then(|| {
            let name = a.live.at.service(Some(primary), Signal::Stats, None)?;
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
    let hist_log = match hist_file.as_mut() {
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

    let mut run = Run {
        dispatch: Dispatch {
            lanes,
            unmodelled: [0; 3],
        },
        routes: names.iter().map(|n| n.2).collect(),
        services: names.iter().map(|n| n.1.clone()).collect(),
        signals: names.iter().map(|n| n.0).collect(),
        stats,
        stats_buf: Vec::with_capacity(64 << 10),
        hist_log,
        epoch_ns,
        primary,
    };
    let started = Instant::now();
    let opts = LoopOptions {
        spin: a.spin,
        stats_every: (a.stats_ms > 0).then(|| Duration::from_millis(a.stats_ms)),
        duration: (a.duration > 0.0).then(|| Duration::from_secs_f64(a.duration)),
    };
    let end = station.run(&mut run, &opts).map_err(anyhow::Error::from)?;
    let Run {
        dispatch, hist_log, ..
    } = run;
    drop(hist_log);
    if let Some(f) = hist_file.as_mut() {
        use std::io::Write;
        f.flush()
            .map_err(|e| anyhow::anyhow!("histogram log: {e}"))?;
    }
    // The first lane's figures at the top (the source the sidecar was started for), every
    // lane's under `lanes`.
    let mut summary = lane_summary(&dispatch.lanes[0]);
    summary["event"] = json!("summary");
    summary["terminated"] = json!(end == LoopEnd::Terminated);
    summary["seconds"] = json!(started.elapsed().as_secs_f64());
    summary["receive_errors"] = json!(station.receive_errors());
    summary["dead_publishers"] = json!(station.dead_publishers());
    summary["wakes"] = super::wakes_json(&station);
    summary["untrusted_publishers"] = json!(station.refused());
    summary["lines_dropped"] = lines_dropped();
    summary["lanes"] = json!(dispatch.lanes.iter().map(lane_summary).collect::<Vec<_>>());
    summary["unmodelled"] = json!({
        "base": dispatch.unmodelled[Source::Base as usize],
        "strong": dispatch.unmodelled[Source::Strong as usize],
    });
    if a.json {
        emit(&summary);
    } else {
        vigil::diag!(Level::Info, "vigil-sidecar", "{summary}");
    }
    Ok(())
}

/// The sidecar as the station's handler: frames to their lanes, results out, stats.
struct Run<'a, 'b> {
    dispatch: Dispatch,
    /// Per input: where its frames go, and its service name.
    routes: Vec<Route>,
    services: Vec<String>,
    signals: Vec<Signal>,
    stats: Option<SignalPublisher<StatsHeader>>,
    stats_buf: Vec<u8>,
    hist_log: Option<IntervalLog<'a, 'b, std::io::BufWriter<std::fs::File>>>,
    epoch_ns: u64,
    primary: Source,
}

impl Handler for Run<'_, '_> {
    fn frame(&mut self, k: usize, signal: Signal, header: &[u8], payload: &[u8]) {
        self.dispatch
            .frame(self.routes[k], signal, &self.services[k], header, payload);
    }

    fn refused(&mut self, k: usize) {
        self.dispatch.refused(self.routes[k]);
    }

    fn publisher_gone(&mut self, k: usize, _died: bool) {
        if self.signals[k] == Signal::Decision {
            self.dispatch.router_gone();
        }
    }

    fn next_deadline_ns(&self) -> Option<u64> {
        self.dispatch.next_deadline()
    }

    fn awaiting(&self) -> bool {
        self.dispatch.awaiting()
    }

    fn after_round(&mut self) {
        self.dispatch.poll();
        for lane in &mut self.dispatch.lanes {
            lane.log_faults();
        }
    }

    fn interval(&mut self, start: u64, end: u64, receive_errors: u64) {
        for lane in &mut self.dispatch.lanes {
            if let Some(p) = &self.stats {
                self.stats_buf.clear();
                let n = lane.out.latency.stats_payload(&mut self.stats_buf);
                let h = stats_header(lane, n, start, end, receive_errors);
                if let Err(e) = p.publish(&h, &self.stats_buf) {
                    lane.out.send_error(&e);
                }
            }
            if let Some(log) = self.hist_log.as_mut() {
                let tag = tag(lane, self.primary);
                let at = (start, end);
                if let Err(e) = lane
                    .out
                    .latency
                    .write_intervals(log, tag, at, self.epoch_ns)
                {
                    vigil::diag!(Level::Warn, "vigil-sidecar", "histogram log: {e}");
                }
            }
            lane.out.latency.end_interval();
        }
    }

    fn finish(&mut self) {
        self.dispatch.flush();
        for lane in &mut self.dispatch.lanes {
            lane.log_faults();
        }
    }

    fn event(&mut self, event: serde_json::Value) {
        emit_live(&event);
    }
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
