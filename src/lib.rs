//! vigil: a zero-copy shared-memory safety monitor for Vision-Language-Action robot policies.
//!
//! The contract of what crosses shared memory is the `ipc-schemas` crate. This library holds what
//! vigil's processes share: iceoryx2 plumbing ([`ipc`]), pure kernels ([`kernels`]), the MCAP log
//! ([`logfile`]), the simulator ([`sim`]), the learned heads ([`heads`]), the attention head
//! selection ([`attention_select`]), the monitors over one attempt's frames ([`sidecar`]), the
//! purification core ([`router`]) and the tools over logs ([`offline`]: replay, calibration,
//! histograms), with small shared pieces ([`timeline`], [`policy`], [`latency`], [`clock`],
//! [`diag`], [`examples`], [`inspect`]). `docs/ARCHITECTURE.md` follows one step through them, says
//! what each module may depend on (checked by `tests/suite/layering.rs`) and where a change goes.
//! The `vigil` binary is a thin set of subcommands around them; the library has no command-line
//! parser.

pub mod attention_select;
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
