//! vigil: a zero-copy shared-memory safety monitor for Vision-Language-Action robot policies.
//!
//! The contract of what crosses shared memory is the `ipc-schemas` crate. This library holds
//! what vigil's processes share, and data flows through it in this order: iceoryx2 plumbing
//! ([`ipc`]: nodes, typed and type-erased ports, discovery, the watch loop) brings frames in
//! place; the monitor kernels ([`kernels`]) are pure functions over their payloads; the MCAP
//! log ([`logfile`]: codec, writer, recorder, reader) records them; the simulator ([`sim`])
//! plays the VLA, robot and operator for tests and demos; the learned heads ([`heads`]) run
//! through `ort`, and [`attnsel`] picks the attention monitor's layer and head from logs; the
//! [`sidecar`] joins each attempt's frames and runs the monitors on them (`vigil sidecar`,
//! `vigil calibrate`), and the [`router`] core decides; [`timeline`] matches `robot_state` to
//! a step by capture time for all of them, with one rule.
//! Beside them: the policy file
//! ([`policy`]), example and corrupted frames ([`examples`]), per-service tallies for `vigil
//! inspect` ([`inspect`]), the injected clock ([`clock`]) and stderr diagnostics ([`diag`]).
//! The `vigil` binary is a thin set of subcommands around them.

pub mod attnsel;
pub mod clock;
pub mod diag;
pub mod examples;
#[cfg(feature = "heads")]
pub mod heads;
pub mod inspect;
pub mod ipc;
pub mod kernels;
pub mod latency;
pub mod logfile;
pub mod offline;
pub mod policy;
pub mod router;
pub mod sidecar;
pub mod sim;
pub mod timeline;

pub use ipc_schemas as schemas;

/// A closed set of values that command lines and configuration files spell by name (the
/// library stays free of any command-line parser; `vigil`'s commands build theirs from this).
pub trait Named: Sized + Copy + 'static {
    /// Every value, in the order help texts list them.
    const ALL: &'static [Self];
    /// The spelling of `self`.
    fn name(self) -> &'static str;
    /// The value spelled `s`, if any.
    fn from_name(s: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|v| v.name() == s)
    }
}
