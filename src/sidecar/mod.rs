//! The sidecar's monitors over one source's frames, without iceoryx2: the process
//! (`src/cmd/sidecar.rs`) and `vigil replay` feed frames to a [`monitor::Monitor`] and publish
//! what it hands back, one `monitor` result per attempt. The monitors' formulas are in
//! docs/MONITORS.md; where this module sits in a step's path, docs/ARCHITECTURE.md.
//!
//! - [`join`] files each frame under its attempt and part, with deadlines;
//! - [`models`] loads the probe, the SAFE head, `attention.toml` and the thresholds;
//! - [`action_attention`] prepares the chosen head's keys and queries and builds M_t;
//! - [`history`] says which attempt of each step advances the episode's SAFE state, and
//!   [`lift_median`] keeps the attention trigger's median lift along the same attempts;
//! - [`contexts`] holds each episode's `context`; [`result`] turns what an attempt gave into
//!   validity, trigger and reason bits, never `safe` by accident; [`fault`] names every fault.
//!
//! Everything after start-up is allocation-free except the ONNX backend.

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
