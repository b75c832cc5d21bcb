//! Minimal leveled logging to stderr, one line per event: `<level> <target>: <message>`.
//!
//! vigil's processes log reasons (rejected frames, dead peers, cleanups) as they happen; the
//! level is set once at start-up from `--log-level`.

use std::sync::atomic::{AtomicU8, Ordering};

/// Log levels, most severe first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, clap::ValueEnum)]
pub enum Level {
    Error = 1,
    Warn = 2,
    Info = 3,
    Debug = 4,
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

/// Prints one log line if `level` is enabled.
pub fn log(level: Level, target: &str, args: core::fmt::Arguments<'_>) {
    if enabled(level) {
        let tag = match level {
            Level::Error => "ERROR",
            Level::Warn => "WARN",
            Level::Info => "INFO",
            Level::Debug => "DEBUG",
        };
        eprintln!("{tag} {target}: {args}");
    }
}

/// `log!(Level::Warn, "sidecar", "rejected {}", reason)`.
#[macro_export]
macro_rules! log {
    ($level:expr, $target:expr, $($arg:tt)*) => {
        $crate::logging::log($level, $target, format_args!($($arg)*))
    };
}
