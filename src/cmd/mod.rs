//! Subcommand implementations of the `vigil` binary.

pub mod attn_select;
#[cfg(feature = "heads")]
pub mod calibrate;
pub mod config;
pub mod demo;
#[cfg(feature = "heads")]
pub mod heads;
pub mod hist;
pub mod inspect;
pub mod ipc;
pub mod log;
pub mod policy;
pub mod record;
#[cfg(feature = "heads")]
pub mod replay;
pub mod router;
pub mod schema;
#[cfg(feature = "heads")]
pub mod sidecar;
pub mod sim;
pub mod sim_offline;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::Args;
use ipc_schemas::{service_name, Scope, Signal, Source};
use vigil::Named;

use crate::Failure;

/// A number of seconds: finite, at least 0 and at most [`MAX_SECONDS`] (so turning it into a
/// `Duration` or nanoseconds cannot overflow). Bad values exit with code 2, never panic.
pub fn seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(v.is_finite() && (0.0..=MAX_SECONDS).contains(&v)) {
        return Err(format!("{s} must be between 0 and {MAX_SECONDS} seconds"));
    }
    Ok(v)
}

/// Longest duration any flag accepts, seconds (about 115 days).
pub const MAX_SECONDS: f64 = 1e7;

/// A rate in Hz between [`MIN_HZ`] and [`MAX_HZ`], so its period is a representable duration.
pub fn hz(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(v.is_finite() && (MIN_HZ..=MAX_HZ).contains(&v)) {
        return Err(format!("{s} must be between {MIN_HZ} and {MAX_HZ} Hz"));
    }
    Ok(v)
}

pub const MIN_HZ: f64 = 1e-3;

/// A finite `f32` flag value in `lo..=hi`; `unit` ends the error message (" patches", "").
pub fn bounded_f32(s: &str, lo: f32, hi: f32, unit: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(v.is_finite() && (lo..=hi).contains(&v)) {
        return Err(format!("{s} must be between {lo} and {hi}{unit}"));
    }
    Ok(v)
}

/// Milliseconds of a pause or timeout flag: at most an hour.
pub fn millis() -> clap::builder::RangedU64ValueParser<u64> {
    clap::builder::RangedU64ValueParser::new().range(0..=3_600_000)
}

/// A payload capacity in bytes: 1 up to the contract's default payload limit.
pub fn payload_bytes(s: &str) -> Result<usize, String> {
    let v: usize = s
        .parse()
        .map_err(|_| format!("{s:?} is not a byte count"))?;
    let max = ipc_schemas::Limits::default().max_payload_bytes;
    if v == 0 || v as u64 > max {
        return Err(format!("{s} must be between 1 and {max} bytes"));
    }
    Ok(v)
}
pub const MAX_HZ: f64 = 1000.0;

/// A clap value parser for a library enum spelled by name (its possible values in `--help`).
pub fn named<T: Named + Send + Sync>() -> impl TypedValueParser<Value = T> {
    PossibleValuesParser::new(T::ALL.iter().map(|v| v.name()))
        .try_map(|s| T::from_name(&s).ok_or_else(|| format!("unknown value {s:?}")))
}

/// The robot whose services a process uses.
#[derive(Args, Debug, Clone)]
pub struct Robot {
    /// First segment of every service name.
    #[arg(long, default_value = "vigil")]
    pub prefix: String,
    /// Robot segment of every service name.
    #[arg(long, default_value = "robot0")]
    pub robot: String,
}

impl Robot {
    /// The service of `signal`: of `source` when the signal has one per source, of `layer`
    /// when it has one per layer.
    pub fn service(
        &self,
        source: Option<Source>,
        signal: Signal,
        layer: Option<u32>,
    ) -> Result<String, Failure> {
        let source = match signal.scope() {
            Scope::PerSource => Some(source.unwrap_or(Source::Base)),
            _ => None,
        };
        service_name(&self.prefix, &self.robot, source, signal, layer).map_err(Failure::usage)
    }
}

/// Flags shared by the live processes.
#[derive(Args, Debug, Clone)]
pub struct LiveArgs {
    #[command(flatten)]
    pub at: Robot,
    /// Model source of per-source services: base or strong.
    #[arg(long, default_value = "base", value_parser = parse_source)]
    pub source: Source,
}

pub(crate) fn parse_source(s: &str) -> Result<Source, String> {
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
        live.at.service(Some(live.source), self.signal, self.layer)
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

/// How long a process waits for its stdout's reader before it gives up on a line it must not
/// lose (a summary, a one-shot command's answer) and goes on.
pub const FLUSH_WAIT: std::time::Duration = std::time::Duration::from_secs(5);

/// Prints one JSON line to stdout and waits (up to [`FLUSH_WAIT`] for room, and as long again
/// until it is written), so a parent process sees it at once. A process keeps running when
/// nobody reads its events any more (a closed pipe, or a full one: `vigil::diag::outlet`).
pub fn emit(value: &serde_json::Value) {
    use vigil::diag::outlet::{self, Stream};
    outlet::line_within(Stream::Stdout, format_args!("{value}"), FLUSH_WAIT);
    outlet::flush(Stream::Stdout, FLUSH_WAIT);
}

/// Queues one JSON line for stdout without waiting: for events from a live loop, which must
/// not stall behind a slow reader (lines that do not fit are dropped and counted,
/// [`lines_dropped`]).
pub fn emit_live(value: &serde_json::Value) {
    use vigil::diag::outlet::{self, Stream};
    outlet::line(Stream::Stdout, format_args!("{value}"));
}

/// Event and diagnostic lines dropped because stdout's or stderr's reader did not keep up, for
/// a process's summary.
pub fn lines_dropped() -> serde_json::Value {
    use vigil::diag::outlet::{dropped, Stream};
    serde_json::json!({"stdout": dropped(Stream::Stdout), "stderr": dropped(Stream::Stderr)})
}

/// A station's wake-ups by frames, and how many of them each input took part in (by service),
/// for a process's summary.
pub fn wakes_json(station: &vigil::ipc::station::Station) -> serde_json::Value {
    let by_input: serde_json::Map<_, _> = station
        .input_wakes()
        .into_iter()
        .map(|(service, n)| (service, serde_json::json!(n)))
        .collect();
    serde_json::json!({"loop": station.wakes(), "by_input": by_input})
}

/// Writes to stdout; when the reader has gone (a closed pipe, as in `vigil schema | head`) the
/// command has nothing left to do and exits quietly with code 0, as Unix tools do, instead of
/// panicking like `print!`.
pub fn write_out(args: core::fmt::Arguments<'_>) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_fmt(args).and_then(|()| out.flush()) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        vigil::diag!(
            vigil::diag::Level::Error,
            "vigil",
            "cannot write to stdout: {e}"
        );
    }
}

/// `println!` for command output: see [`write_out`].
macro_rules! outln {
    () => { $crate::cmd::write_out(format_args!("\n")) };
    ($($arg:tt)*) => { $crate::cmd::write_out(format_args!("{}\n", format_args!($($arg)*))) };
}

/// `print!` for command output: see [`write_out`].
macro_rules! out {
    ($($arg:tt)*) => { $crate::cmd::write_out(format_args!($($arg)*)) };
}

pub(crate) use {out, outln};
