//! The sidecar (DESIGN §1–3): it subscribes to a robot's signals, joins each attempt's frames,
//! runs the monitor kernels and heads on them and publishes one `monitor` result per attempt.
//!
//! Data flow: `vigil sidecar` (`src/cmd/sidecar.rs`) receives frames in place and hands them to
//! a [`monitor::Monitor`], which files each under its attempt in the [`join`] buffer and
//! computes what the part allows as it arrives — pooling and the heads on `hidden`
//! ([`models`]: probe, SAFE head, `attention.toml`, thresholds), the chosen head's keys and
//! queries and M_t ([`action_attention`]), decoding and d_t on `action`, c_t on the region around p̂ —
//! with the SAFE state taken from the [`history`] (which attempt of each step advances it),
//! and the attention trigger on the median lift of a [`lift_median`] of steps;
//! a complete or expired attempt becomes a result ([`result`]: validity, triggers, reasons,
//! never `safe` by accident). The episode's context comes from [`contexts`], and every fault
//! kind counted has its text in [`fault`]. [`crate::latency`] keeps the stage histograms; calibration and the in-process
//! simulator run live above it, in [`crate::offline`]. Everything after start-up is allocation-free except the ONNX backend.

pub mod action_attention;
pub mod contexts;
pub mod fault;
pub mod history;
pub mod join;
pub mod lift_median;
#[cfg(feature = "heads")]
pub mod models;
#[cfg(feature = "heads")]
pub mod monitor;
pub mod result;
