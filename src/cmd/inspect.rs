//! `vigil inspect`: like `ros2 topic hz` and `echo` for vigil — the live services of a robot
//! and their nodes, per-service rate, payload size, last header and rejected frames by reason.
//! It samples for `--duration` seconds (or until SIGINT/SIGTERM), then prints a summary.

use core::time::Duration;
use std::time::Instant;

use clap::Args as ClapArgs;
use iceoryx2::prelude::*;
use serde_json::json;
use vigil::clock::monotonic_ns;
use vigil::inspect::Tally;
use vigil::ipc::discover::{nodes, ServiceInfo};
use vigil::ipc::watch::{RoundEnd, Watch};
use vigil::ipc::{create_node, IpcEnv};

use super::emit;
use super::outln;
use crate::Failure;

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// First segment of the service names to inspect.
    #[arg(long, default_value = "vigil")]
    pub prefix: String,
    /// Robot to inspect; every robot under the prefix when omitted.
    #[arg(long)]
    pub robot: Option<String>,
    /// Seconds to sample before printing the summary (0: until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0.0, value_parser = super::seconds)]
    pub duration: f64,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Services are looked up again this often, so late publishers are picked up.
const ROUND: Duration = Duration::from_millis(500);

pub fn run(a: &Args) -> Result<(), Failure> {
    let env = IpcEnv::from_env();
    let node = create_node("vigil-inspect", &env)?.node;
    let mut watch = Watch::new(
        &node,
        env.config()?,
        &a.prefix,
        a.robot.as_deref(),
        "vigil-inspect",
    );
    let started = Instant::now();
    let until = (a.duration > 0.0).then(|| Duration::from_secs_f64(a.duration));
    let mut tallies: Vec<Tally> = Vec::new();
    emit(&json!({"event": "inspecting", "prefix": a.prefix, "robot": a.robot}));
    loop {
        watch.discover().map_err(anyhow::Error::from)?;
        tallies.resize_with(watch.infos.len(), Tally::default);
        let left = until.map(|u| u.saturating_sub(started.elapsed()));
        let round = left.map_or(ROUND, |l| l.min(ROUND));
        let end = watch
            .round(round, &mut |i, info, header, payload| {
                tallies[i].add(info.signal, info.source, header, payload, monotonic_ns())
            })
            .map_err(anyhow::Error::from)?;
        if end == RoundEnd::Terminate || until.is_some_and(|u| started.elapsed() >= u) {
            break;
        }
    }
    report(
        a,
        started.elapsed(),
        watch.config(),
        &watch.infos,
        &tallies,
        &watch.skipped,
    )
}

fn report(
    a: &Args,
    elapsed: Duration,
    config: &Config,
    infos: &[ServiceInfo],
    tallies: &[Tally],
    skipped: &[ServiceInfo],
) -> Result<(), Failure> {
    let nodes = nodes(config)?;
    let services: Vec<_> = infos
        .iter()
        .zip(tallies)
        .map(|(i, t)| {
            let header = (!t.last_header.is_empty())
                .then(|| ipc_schemas::mirror::header_json(&i.header_type, &t.last_header))
                .flatten()
                .and_then(|h| serde_json::from_str::<serde_json::Value>(&h).ok());
            json!({
                "name": i.name, "robot": i.robot, "signal": i.signal.as_str(),
                "source": i.source.map(|s| s.as_str()), "layer": i.layer,
                "header_type": i.header_type, "nodes": i.nodes,
                "frames": t.frames, "rate_hz": t.rate_hz(),
                "payload_bytes_last": t.payload_last, "payload_bytes_mean": t.payload_mean(),
                "rejected": t.rejected, "last_header": header,
            })
        })
        .collect();
    let incompatible: Vec<_> = skipped.iter().map(|i| json!({"name": i.name, "header_type": i.header_type, "expected": i.signal.header_type_name()})).collect();
    if a.json {
        emit(
            &json!({"event": "summary", "duration_s": elapsed.as_secs_f64(), "nodes": nodes, "services": services, "skipped": incompatible}),
        );
        return Ok(());
    }
    outln!("nodes ({}):", nodes.len());
    for n in &nodes {
        outln!("  {:<13} {}", n.state, n.name.as_deref().unwrap_or("-"));
    }
    outln!(
        "\n{:<44} {:>8} {:>9} {:>10}  rejected",
        "service",
        "frames",
        "rate Hz",
        "payload B"
    );
    for s in &services {
        let rate = s["rate_hz"]
            .as_f64()
            .map_or("-".to_string(), |r| format!("{r:.1}"));
        let (frames, bytes) = (s["frames"].to_string(), s["payload_bytes_last"].to_string());
        let name = s["name"].as_str().unwrap_or("");
        outln!(
            "{name:<44} {frames:>8} {rate:>9} {bytes:>10}  {}",
            s["rejected"]
        );
    }
    for s in &incompatible {
        outln!(
            "skipped {} (header {}, expected {})",
            s["name"],
            s["header_type"],
            s["expected"]
        );
    }
    Ok(())
}
