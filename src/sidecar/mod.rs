//! The sidecar (DESIGN §1–3): it subscribes to a robot's signals, joins each attempt's frames,
//! runs the monitor kernels and heads on them and publishes one `monitor` result per attempt.
//! Built so far, pure and allocation-free after start-up: the join buffer ([`join`]), which
//! decides which attempt a frame belongs to and when an attempt is complete, late or evicted,
//! the SAFE history ([`history`]), which decides which attempt of each step advances the
//! episode's recurrent state, and the result ([`result`]): validity, triggers and reasons from
//! what an attempt gave, so that nothing missing or broken reads as `safe`.

pub mod attend;
pub mod calibrate;
pub mod history;
pub mod join;
pub mod latency;
#[cfg(feature = "heads")]
pub mod models;
#[cfg(feature = "heads")]
pub mod monitor;
pub mod result;
#[cfg(feature = "heads")]
pub mod simrun;
