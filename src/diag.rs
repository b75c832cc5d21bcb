//! Diagnostics: leveled lines on stderr, one per event: `<level> <target>: <message>`.
//!
//! vigil's processes report reasons (rejected frames, dead peers, cleanups) as they happen; the
//! level is set once at start-up from `--log-level`. (A *log* in vigil is the MCAP file of a
//! run, [`crate::logfile`]; the recorder copies its own diagnostics into it as `foxglove.Log`.)
//! Lines go through [`outlet`], so a stderr nobody reads never blocks the loop that reports.

use std::sync::atomic::{AtomicU8, Ordering};

pub mod outlet;

/// Log levels, most severe first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Error = 1,
    Warn = 2,
    Info = 3,
    Debug = 4,
}

impl crate::Named for Level {
    const ALL: &'static [Level] = &[Level::Error, Level::Warn, Level::Info, Level::Debug];
    fn name(self) -> &'static str {
        match self {
            Level::Error => "error",
            Level::Warn => "warn",
            Level::Info => "info",
            Level::Debug => "debug",
        }
    }
}

static LEVEL: AtomicU8 = AtomicU8::new(Level::Info as u8);

/// Sets the most verbose level that is printed.
pub fn set_level(level: Level) {
    LEVEL.store(level as u8, Ordering::Relaxed);
}

/// Whether `level` is printed.
pub fn enabled(level: Level) -> bool {
    level as u8 <= LEVEL.load(Ordering::Relaxed)
}

/// Prints one diagnostic line if `level` is enabled.
pub fn print(level: Level, target: &str, args: core::fmt::Arguments<'_>) {
    if enabled(level) {
        let tag = match level {
            Level::Error => "ERROR",
            Level::Warn => "WARN",
            Level::Info => "INFO",
            Level::Debug => "DEBUG",
        };
        outlet::line(
            outlet::Stream::Stderr,
            format_args!("{tag} {target}: {args}"),
        );
    }
}

/// `diag!(Level::Warn, "sidecar", "rejected {}", reason)`.
#[macro_export]
macro_rules! diag {
    ($level:expr, $target:expr, $($arg:tt)*) => {
        $crate::diag::print($level, $target, format_args!($($arg)*))
    };
}
