//! vigil: a zero-copy shared-memory safety monitor for Vision-Language-Action robot policies.
//!
//! The contract of what crosses shared memory is the `ipc-schemas` crate. This library holds
//! what vigil's processes share: iceoryx2 plumbing ([`ipc`]), signal-agnostic taps for tools
//! ([`tap`]), example frames ([`examples`]), the injected clock ([`clock`]) and logging
//! ([`logging`]). The `vigil` binary is a thin set of subcommands around them.

pub mod clock;
pub mod examples;
pub mod inspect;
pub mod ipc;
pub mod kernels;
pub mod logfile;
pub mod logging;
pub mod policy;
pub mod router;
pub mod sim;
pub mod tap;
pub mod watch;

pub use ipc_schemas as schemas;
