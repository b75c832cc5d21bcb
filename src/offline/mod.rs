//! Offline: vigil over recorded logs rather than live shared memory. [`replay`] feeds a log's
//! frames to the sidecar's own `Monitor`, compares its results with the live ones the log
//! holds and labels them with the episodes' outcomes, for evaluation and calibration on a
//! user's own robot; [`calibrate`] turns episodes (from logs, or the simulator run in-process
//! by [`in_process`]) into thresholds with their guarantees and evaluates them, drawing its plots
//! with [`plot`]; [`hist`] reads the processes' latency histograms back (interval logs,
//! `stats` frames) into percentiles and plots. It sits above the sidecar's monitor, the
//! simulator, the latency stages and the log reader; none of them depends on it.

pub mod calibrate;
pub mod hist;
#[cfg(feature = "heads")]
pub mod in_process;
pub mod plot;
#[cfg(feature = "heads")]
pub mod replay;
