//! `vigil router`: purification and escalation as a process (docs/ROUTER.md). It subscribes to
//! `action` and `monitor` of both sources, `context` of both, `robot_state`, `episode`,
//! `operator` (and `truth` with `--truth`), runs the station's event loop
//! ([`vigil::ipc::station`]) around the router core ([`vigil::router::live`]), and publishes
//! `command`, `rerun` (per source), `decision` and `stats`. SIGINT/SIGTERM or `--duration` end
//! the run; `--report` then gets the cost account, and a summary is printed.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Args as ClapArgs;
use ipc_schemas::*;
use serde_json::json;
use vigil::clock::MonotonicClock;
use vigil::diag::Level;
use vigil::ipc::env::{create_node, IpcEnv};
use vigil::ipc::ports::SignalPublisher;
use vigil::ipc::station::{InputSpec, LoopEnd, LoopOptions, Order, Station};
use vigil::ipc::trust::TrustRule;
use vigil::policy::Policy;
use vigil::router::live::{Feed, Live, LiveStats, Outputs};
use vigil::router::{Alert, DecisionRecord, Expectations, Router, RouterConfig};

use super::{emit, emit_live, lines_dropped, millis, seconds};
use crate::Failure;

/// The subscriber port name (publishers can wait for it).
pub const PORT_NAME: &str = "vigil-router";

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    pub at: super::Robot,
    /// Policy file the chunks are checked against (default: the example policy,
    /// `config/policy.example.toml`).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Monitor-only: command the VLA's chunk unchanged and record what the router would have
    /// done (`would_have` in each decision).
    #[arg(long)]
    pub shadow: bool,
    /// Set a field of the router's configuration (repeatable): `deadlines.step_ns=400000000`,
    /// `hierarchy.repeat_max=1`, `cost.strong=8.0`. In a `--config` file these are its tables
    /// (`[deadlines]` with `step_ns = 400000000`). Unknown fields are refused.
    #[arg(long = "set", value_name = "FIELD=VALUE")]
    pub set: Vec<String>,
    /// Write the cost account (JSON) here at exit, also on SIGINT/SIGTERM.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Accept SIGNAL only from the iceoryx2 node named NODE (repeatable; `*=NODE` for every
    /// signal without rules of its own), e.g. `monitor=vigil-sidecar`. Without rules, any node
    /// of this Unix user is accepted; a publisher running as another user never is.
    #[arg(long = "trust", value_name = "SIGNAL=NODE")]
    pub trust: Vec<TrustRule>,
    /// Also read the simulator's `truth`, for the missed-risk rate of the cost account (no
    /// decision reads it).
    #[arg(long)]
    pub truth: bool,
    /// Poll the subscribers instead of sleeping on the WaitSet (burns a core).
    #[arg(long)]
    pub spin: bool,
    /// Publish counters and latency histograms on `stats` every this many ms (0: never).
    #[arg(long, default_value_t = 1000, value_parser = millis())]
    pub stats_ms: u64,
    /// Stop after this many seconds (0: run until SIGINT or SIGTERM).
    #[arg(long, default_value = "0", value_parser = seconds)]
    pub duration: f64,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// The router's configuration: the defaults, `--shadow`, then each `--set` in order.
pub fn router_config(a: &Args) -> Result<RouterConfig, Failure> {
    let mut tree = toml::Value::try_from(RouterConfig::default())
        .map_err(|e| anyhow::anyhow!("the default router configuration: {e}"))?;
    for s in &a.set {
        let (path, value) = s
            .split_once('=')
            .ok_or_else(|| Failure::usage(anyhow::anyhow!("--set {s}: expected FIELD=VALUE")))?;
        let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        let mut at = &mut tree;
        let keys: Vec<&str> = path.split('.').collect();
        for (i, key) in keys.iter().enumerate() {
            let table = at.as_table_mut().ok_or_else(|| {
                Failure::usage(anyhow::anyhow!("--set {s}: `{key}` is inside a value"))
            })?;
            if i + 1 == keys.len() {
                table.insert((*key).to_string(), value.clone());
                break;
            }
            at = table
                .entry((*key).to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        }
    }
    let mut cfg: RouterConfig = tree
        .try_into()
        .map_err(|e: toml::de::Error| Failure::usage(anyhow::anyhow!("--set: {e}")))?;
    cfg.shadow |= a.shadow;
    cfg.check().map_err(Failure::usage)?;
    Ok(cfg)
}

/// The inputs: what each carries, and how the loop reads it.
fn feeds(a: &Args) -> Vec<(Feed, Option<Source>, Order)> {
    let mut f = Vec::new();
    for s in [Source::Base, Source::Strong] {
        f.push((Feed::Context, Some(s), Order::Quiet));
    }
    f.extend([
        (Feed::RobotState, None, Order::Quiet),
        (Feed::Episode, None, Order::Side),
        (Feed::Operator, None, Order::Side),
    ]);
    if a.truth {
        f.push((Feed::Truth, Some(Source::Base), Order::Quiet));
    }
    for s in [Source::Base, Source::Strong] {
        f.push((Feed::Action(s), Some(s), Order::Stream));
        f.push((Feed::Monitor(s), Some(s), Order::Stream));
    }
    f
}

/// The process's publishers and what went through them.
struct Ports {
    command: SignalPublisher<CommandHeader>,
    decision: SignalPublisher<DecisionHeader>,
    rerun: [SignalPublisher<RerunHeader>; 2],
    stats: Option<SignalPublisher<StatsHeader>>,
    stats_buf: Vec<u8>,
    tally: Tally,
}

/// Counts for the summary.
#[derive(Default, serde::Serialize)]
struct Tally {
    commands: u64,
    holds: u64,
    reruns: u64,
    decisions: u64,
    /// By `Decision` code (index).
    by_decision: [u64; 8],
    latched: u64,
    alerts: u64,
    send_errors: u64,
}

impl Ports {
    fn send_error(&mut self, e: &dyn std::fmt::Display) {
        self.tally.send_errors += 1;
        let n = self.tally.send_errors;
        if n <= 10 || n.is_power_of_two() {
            vigil::diag!(
                Level::Warn,
                "vigil-router",
                "cannot publish: {e} ({n} so far)"
            );
        }
    }
}

impl Outputs for Ports {
    fn command(&mut self, h: &CommandHeader, chunk: &[f32]) {
        let mut h = *h;
        h.common.t_publish_ns = vigil::clock::monotonic_ns();
        match self.command.publish(&h, bytemuck::cast_slice(chunk)) {
            Ok(_) => {
                self.tally.commands += 1;
                self.tally.holds += u64::from(h.flags & CommandFlags::HOLD != 0);
            }
            Err(e) => self.send_error(&e),
        }
    }

    fn rerun(&mut self, h: &RerunHeader) {
        let port = match Source::try_from(h.common.source) {
            Ok(Source::Strong) => &self.rerun[1],
            _ => &self.rerun[0],
        };
        let mut h = *h;
        h.common.t_publish_ns = vigil::clock::monotonic_ns();
        match port.publish(&h, &[]) {
            Ok(_) => self.tally.reruns += 1,
            Err(e) => self.send_error(&e),
        }
    }

    fn decision(&mut self, h: &DecisionHeader, r: &DecisionRecord) {
        // `t_publish_ns` is when the frame is sent (the record's decision time is before the
        // step's command went out).
        let mut h = *h;
        h.common.t_publish_ns = vigil::clock::monotonic_ns();
        if let Err(e) = self.decision.publish(&h, &[]) {
            self.send_error(&e);
        }
        self.tally.decisions += 1;
        self.tally.by_decision[h.decision as usize % 8] += 1;
        self.tally.latched += u64::from(r.latched);
    }

    fn alert(&mut self, a: &Alert) {
        self.tally.alerts += 1;
        vigil::diag!(Level::Warn, "vigil-router", "{}", a.message());
        emit_live(&json!({"event": "alert", "alert": a, "message": a.message()}));
    }

    fn event(&mut self, event: serde_json::Value) {
        emit_live(&event);
    }

    fn interval(&mut self, live: &mut LiveStats<'_>, start: u64, end: u64) {
        let Some(p) = &self.stats else {
            return;
        };
        self.stats_buf.clear();
        let n = live.latency.stats_payload(&mut self.stats_buf);
        let c = live.router.counters();
        let mut h = StatsHeader {
            common: Common::new(Source::None, 0, 0, 0),
            process: ProcessKind::Router.into(),
            n_histograms: n,
            interval_start_ns: start,
            interval_end_ns: end,
            ..Default::default()
        };
        (h.common.t_capture_ns, h.common.t_publish_ns) = (end, end);
        for (counter, value) in [
            (Counter::FramesIn, live.turned.frames),
            (
                Counter::FramesOut,
                self.tally.commands + self.tally.decisions,
            ),
            (
                Counter::Rejected,
                c.rejected + live.turned.header_size + live.turned.untrusted,
            ),
            (Counter::Dropped, c.ignored),
            (Counter::DeadlineMissed, c.step_timeouts + c.stage_timeouts),
            (Counter::Triggers, live.router.report().triggered),
            (Counter::LoanFailed, self.tally.send_errors),
            (Counter::ReceiveErrors, live.receive_errors),
        ] {
            h.counters[counter as usize] = value;
        }
        if let Err(e) = p.publish(&h, &self.stats_buf) {
            self.send_error(&e);
        }
    }
}

/// The policy: `--policy`, or the built-in example.
fn policy(a: &Args) -> Result<(Policy, String), Failure> {
    match &a.policy {
        Some(p) => Ok((
            Policy::load(p).map_err(Failure::usage)?,
            p.display().to_string(),
        )),
        None => Ok((
            Policy::example().map_err(Failure::usage)?,
            vigil::policy::EXAMPLE_PATH.to_string(),
        )),
    }
}

fn write_report(path: &std::path::Path, report: &serde_json::Value) -> Result<(), Failure> {
    let text = serde_json::to_string_pretty(report).map_err(anyhow::Error::from)?;
    std::fs::write(path, text + "\n")
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()).into())
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let cfg = router_config(a)?;
    let (policy, policy_path) = policy(a)?;
    if let Some(p) = &a.report {
        // Refused now rather than after the run: the account would be lost.
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(p)
            .map_err(|e| Failure::usage(anyhow::anyhow!("--report {}: {e}", p.display())))?;
    }
    let router = Router::new(
        cfg.clone(),
        &policy,
        Arc::new(MonotonicClock),
        Expectations::default(),
    )
    .map_err(Failure::usage)?;
    let feeds = feeds(a);
    let mut specs = Vec::with_capacity(feeds.len());
    for (feed, source, order) in &feeds {
        specs.push(InputSpec {
            signal: feed.signal(),
            service: a.at.service(*source, feed.signal(), None)?,
            order: *order,
        });
    }
    let node = create_node("vigil-router", &IpcEnv::from_env())?.node;
    let mut station = Station::open(&node, &specs, PORT_NAME, ("vigil-router", a.trust.clone()))
        .map_err(anyhow::Error::from)?;
    let chunk_bytes = cfg.max_chunk_len as usize * MAX_ACTION_DIM * 4;
    let ports = Ports {
        command: SignalPublisher::open(
            &node,
            &a.at.service(None, Signal::Command, None)?,
            chunk_bytes,
        )?,
        decision: SignalPublisher::open(&node, &a.at.service(None, Signal::Decision, None)?, 0)?,
        rerun: [
            SignalPublisher::open(
                &node,
                &a.at.service(Some(Source::Base), Signal::Rerun, None)?,
                0,
            )?,
            SignalPublisher::open(
                &node,
                &a.at.service(Some(Source::Strong), Signal::Rerun, None)?,
                0,
            )?,
        ],
        stats: match a.stats_ms {
            0 => None,
            _ => Some(SignalPublisher::open(
                &node,
                &a.at.service(None, Signal::Stats, None)?,
                4 << 10,
            )?),
        },
        stats_buf: Vec::with_capacity(4 << 10),
        tally: Tally::default(),
    };
    emit(&json!({
        "event": "router",
        "policy": policy_path,
        "shadow": cfg.shadow,
        "config": cfg,
        "inputs": specs.iter().map(|s| s.service.clone()).collect::<Vec<_>>(),
    }));
    let mut live = Live::new(router, feeds.iter().map(|f| f.0).collect(), ports);
    let opts = LoopOptions {
        spin: a.spin,
        stats_every: (a.stats_ms > 0).then(|| Duration::from_millis(a.stats_ms)),
        duration: (a.duration > 0.0).then(|| Duration::from_secs_f64(a.duration)),
    };
    let started = Instant::now();
    let end = station.run(&mut live, &opts).map_err(anyhow::Error::from)?;
    let report = serde_json::to_value(live.router().report()).map_err(anyhow::Error::from)?;
    if let Some(p) = &a.report {
        write_report(p, &report)?;
    }
    let tally = &live.outputs().tally;
    let by_decision: serde_json::Map<String, serde_json::Value> =
        <Decision as ipc_schemas::layout::CodeEnum>::variants()
            .iter()
            .map(|v| {
                (
                    v.name.to_string(),
                    json!(tally.by_decision[v.code as usize % 8]),
                )
            })
            .collect();
    let summary = json!({
        "event": "summary",
        "terminated": end == LoopEnd::Terminated,
        "seconds": started.elapsed().as_secs_f64(),
        "shadow": live.router().shadow(),
        "latched": live.router().latched(),
        "sidecar_dead": live.router().sidecar_dead(),
        "counters": live.router().counters(),
        "turned_away": live.turned(),
        "outputs": tally,
        "decisions": by_decision,
        "latency": live.latency().summary(),
        "receive_errors": station.receive_errors(),
        "dead_publishers": station.dead_publishers(),
        "wakes": super::wakes_json(&station),
        "untrusted_publishers": station.refused(),
        "lines_dropped": lines_dropped(),
        "cost": report,
    });
    if a.json {
        emit(&summary);
    } else {
        vigil::diag!(Level::Info, "vigil-router", "{summary}");
    }
    Ok(())
}
