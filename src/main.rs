//! The `vigil` binary: one subcommand per process or tool. Exit codes: 0 success, 2 bad usage
//! or bad input, 1 any other failure.

mod cmd;

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use vigil::diag::{self, Level};

/// vigil: a zero-copy shared-memory safety monitor for Vision-Language-Action robot policies.
///
/// iceoryx2 files go where VIGIL_IOX2_ROOT (directory) and VIGIL_IOX2_PREFIX (file-name
/// prefix) say, starting from the iceoryx2 config file VIGIL_IOX2_CONFIG when set.
#[derive(Parser, Debug)]
#[command(name = "vigil", version, about, long_about = None, args_override_self = true)]
struct Cli {
    /// TOML file of flags for the command (`deadline_ms = 20` is `--deadline-ms 20`); flags
    /// after it on the command line override it, unknown keys are refused; a table is nested
    /// settings (`[deadlines]` … is `--set deadlines.…`, for `vigil router`).
    #[arg(long, global = true)]
    config: Option<std::path::PathBuf>,

    /// Most verbose log level printed to stderr.
    #[arg(long, global = true, value_parser = cmd::named::<Level>(), default_value = "info")]
    log_level: Level,

    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Print the shared-memory contract: layouts, codes and services.
    Schema(cmd::schema::Args),
    /// The simulated VLA, robot and operator (or the stronger model with --role strong).
    Sim(cmd::sim::Args),
    /// Live services of a robot: rates, payload sizes, last headers, rejected frames.
    Inspect(cmd::inspect::Args),
    /// Low-level IPC tools: publish, receive and list frames and nodes.
    #[command(subcommand)]
    Ipc(cmd::ipc::IpcCommand),
    /// Policy files: check one.
    #[command(subcommand)]
    Policy(cmd::policy::PolicyCommand),
    /// vigil end to end as processes (recorder, sidecar, router, stronger model, simulated VLA
    /// in closed loop), then what it prevented, what it cost, and the log.
    Demo(cmd::demo::Args),
    /// Purification and escalation: approve safe chunks, repair, re-run, fall back, ask the
    /// stronger model or stop; publishes `command`, `rerun` and `decision`.
    Router(cmd::router::Args),
    /// Record every vigil service of a robot into one MCAP file (the only log writer).
    Record(cmd::record::Args),
    /// MCAP logs: inspect one, or recover a damaged one.
    #[command(subcommand)]
    Log(cmd::log::LogCommand),
    /// Choose the attention monitor's layer and head from logged rollouts (attention.toml).
    AttnSelect(cmd::attn_select::Args),
    /// Latency percentiles per process and stage from interval logs (--hist-log) or a vigil
    /// log's stats, runs side by side, corrected for coordinated omission, plotted.
    Hist(cmd::hist::Args),
    /// Thresholds at a chosen α from logged (or simulated) episodes, and held-out detection rates.
    #[cfg(feature = "heads")]
    Calibrate(cmd::calibrate::Args),
    /// The monitors: join each attempt's frames, score them, publish `monitor` results.
    #[cfg(feature = "heads")]
    Sidecar(cmd::sidecar::Args),
    /// Recorded logs through the monitors: every result again (bit for bit the live ones with
    /// the same models), compared with the log's and labelled, as CSV and as a vigil log.
    #[cfg(feature = "heads")]
    Replay(cmd::replay::Args),
    /// Learned monitor heads (ONNX): check a model directory, score features with it.
    #[cfg(feature = "heads")]
    #[command(subcommand)]
    Heads(cmd::heads::HeadsCommand),
}

/// A failure with the exit code it maps to.
#[derive(Debug)]
pub struct Failure {
    pub code: u8,
    pub error: anyhow::Error,
}

impl Failure {
    /// Bad usage or bad input: exit code 2.
    pub fn usage(error: impl Into<anyhow::Error>) -> Self {
        Failure {
            code: 2,
            error: error.into(),
        }
    }
}

impl<E: Into<anyhow::Error>> From<E> for Failure {
    fn from(error: E) -> Self {
        Failure {
            code: 1,
            error: error.into(),
        }
    }
}

fn main() -> ExitCode {
    // Before anything prints: stdout and stderr through rings that a stalled reader cannot
    // block (`vigil::diag::outlet`).
    diag::outlet::start();
    // What was queued before a panic is written before the panic's own message.
    let report = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        diag::outlet::flush(
            diag::outlet::Stream::Stderr,
            std::time::Duration::from_secs(1),
        );
        report(info);
    }));
    let code = run();
    for stream in [diag::outlet::Stream::Stdout, diag::outlet::Stream::Stderr] {
        diag::outlet::flush(stream, cmd::FLUSH_WAIT);
    }
    code
}

fn run() -> ExitCode {
    let args = match cmd::config::expand(std::env::args_os().collect()) {
        Ok(a) => a,
        Err(e) => {
            vigil::diag!(Level::Error, "vigil", "{e}");
            return ExitCode::from(2);
        }
    };
    let cli = Cli::parse_from(args);
    diag::set_level(cli.log_level);
    // Before any port exists: every loop ends on SIGINT/SIGTERM through this latch.
    if let Err(e) = vigil::ipc::shutdown::install() {
        vigil::diag!(Level::Error, "vigil", "{e}");
        return ExitCode::from(1);
    }
    iceoryx2::prelude::set_log_level(match cli.log_level {
        Level::Debug => iceoryx2::prelude::LogLevel::Info,
        Level::Info | Level::Warn => iceoryx2::prelude::LogLevel::Warn,
        Level::Error => iceoryx2::prelude::LogLevel::Error,
    });
    let result = match cli.command {
        Command::Schema(args) => cmd::schema::run(&args),
        Command::Sim(args) => cmd::sim::run(&args),
        Command::Inspect(args) => cmd::inspect::run(&args),
        Command::Ipc(c) => cmd::ipc::run(c),
        Command::Policy(c) => cmd::policy::run(c),
        Command::Demo(args) => cmd::demo::run(&args),
        Command::Record(args) => cmd::record::run(&args),
        Command::Router(args) => cmd::router::run(&args),
        Command::Log(c) => cmd::log::run(c),
        Command::AttnSelect(args) => cmd::attn_select::run(&args),
        Command::Hist(args) => cmd::hist::run(&args),
        #[cfg(feature = "heads")]
        Command::Sidecar(args) => cmd::sidecar::run(&args),
        #[cfg(feature = "heads")]
        Command::Replay(args) => cmd::replay::run(&args),
        #[cfg(feature = "heads")]
        Command::Calibrate(args) => cmd::calibrate::run(&args),
        #[cfg(feature = "heads")]
        Command::Heads(c) => cmd::heads::run(c),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            vigil::diag!(Level::Error, "vigil", "{:#}", f.error);
            ExitCode::from(f.code)
        }
    }
}
