//! Subcommand implementations of the `vigil` binary.

pub mod demo;
pub mod inspect;
pub mod ipc;
pub mod log;
pub mod policy;
pub mod record;
pub mod schema;
pub mod sim;

use clap::Args;
use ipc_schemas::{service_name, Scope, Signal, Source};

use crate::Failure;

/// Flags shared by the live processes.
#[derive(Args, Debug, Clone)]
pub struct LiveArgs {
    /// First segment of every service name.
    #[arg(long, default_value = "vigil")]
    pub prefix: String,
    /// Robot segment of every service name.
    #[arg(long, default_value = "robot0")]
    pub robot: String,
    /// Model source of per-source services: base or strong.
    #[arg(long, default_value = "base", value_parser = parse_source)]
    pub source: Source,
}

fn parse_source(s: &str) -> Result<Source, String> {
    match Source::from_name(s) {
        Some(src @ (Source::Base | Source::Strong)) => Ok(src),
        _ => Err(format!("unknown source {s:?}: expected base or strong")),
    }
}

/// A signal and, for layered ones, its layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Target {
    pub signal: Signal,
    pub layer: Option<u32>,
}

impl Target {
    /// The service name of this target under `live`.
    pub fn service(&self, live: &LiveArgs) -> Result<String, Failure> {
        let source = (self.signal.scope() == Scope::PerSource).then_some(live.source);
        service_name(&live.prefix, &live.robot, source, self.signal, self.layer)
            .map_err(Failure::usage)
    }
}

/// Parses `--signal` values (`action`, `hidden:8`) or, with `all`, every signal;
/// layered signals without a layer get `default_layer`.
pub fn targets(specs: &[String], all: bool, default_layer: u32) -> Result<Vec<Target>, Failure> {
    if all {
        return Ok(Signal::ALL
            .iter()
            .map(|&signal| Target {
                signal,
                layer: signal.layered().then_some(default_layer),
            })
            .collect());
    }
    if specs.is_empty() {
        return Err(Failure::usage(anyhow::anyhow!(
            "name at least one --signal, or pass --all"
        )));
    }
    specs
        .iter()
        .map(|spec| {
            let (name, layer) = match spec.split_once(':') {
                Some((n, l)) => {
                    let layer = l.parse::<u32>().map_err(|_| {
                        Failure::usage(anyhow::anyhow!("bad layer in --signal {spec:?}"))
                    })?;
                    (n, Some(layer))
                }
                None => (spec.as_str(), None),
            };
            let signal = Signal::from_name(name).ok_or_else(|| {
                Failure::usage(anyhow::anyhow!("unknown signal {name:?} in --signal"))
            })?;
            let layer = match (signal.layered(), layer) {
                (true, None) => Some(default_layer),
                (false, Some(_)) => {
                    return Err(Failure::usage(anyhow::anyhow!(
                        "signal {name} takes no layer"
                    )))
                }
                (_, l) => l,
            };
            Ok(Target { signal, layer })
        })
        .collect()
}

/// Prints one JSON line to stdout and flushes, so a parent process sees it at once.
pub fn emit(value: &serde_json::Value) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{value}");
    let _ = out.flush();
}
