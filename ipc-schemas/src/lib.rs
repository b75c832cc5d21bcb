//! vigil's shared-memory contract: the single source of truth for everything that crosses
//! iceoryx2 between a VLA process and vigil's processes.
//!
//! A frame is an iceoryx2 sample whose user header is one of the `#[repr(C)]` headers in
//! [`vla`] and [`records`] (each starting with [`Common`]) and whose payload is a `[u8]` slice
//! laid out as the header says. Integer codes live in [`codes`], names and QoS of services in
//! [`service`], hashes in [`hash`], and one validation function per frame kind in
//! [`validate`]. The Python mirror (`python/vigil_ipc/_contract.py`) and the byte-by-byte
//! reference (`README.md`) are rendered from these definitions by [`mirror`].

pub mod codes;
pub mod hash;
pub mod layout;
pub mod mirror;
pub mod proto;
pub mod records;
pub mod service;
pub mod validate;
pub mod vla;

pub use codes::*;
pub use layout::{BitSet, CodeEnum, Contract};
pub use records::*;
pub use service::{service_name, Scope, Signal, SignalHeader};
pub use validate::{Expect, FrameError, Limits};
pub use vla::*;

/// Version of this contract; every frame carries it in `Common::schema_version` and every
/// type name ends in `/v<SCHEMA_VERSION>`.
///
/// - v1: `[u8]` payloads aligned to 64 bytes (which made iceoryx2 reserve 64 bytes per byte).
/// - v2: payloads are slices of 64-byte [`service::PayloadBlock`]s whose byte length is
///   `Common::payload_len` (formerly `reserved1`); per-signal QoS sized for the signal's
///   subscribers (see `Signal::qos`).
/// - v3: `TruthHeader` carries the episode's `Cause` (simulator v2: outcomes come from the
///   world, so the mode is no longer the outcome).
pub const SCHEMA_VERSION: u32 = 4;

/// How much older than a step's `t_capture_ns` its `robot_state` may be. A step is matched
/// to **the latest `robot_state` captured at or before its `t_capture_ns`**, if that one is at
/// most this much older; otherwise it has none (`missing_input`). Receivers may configure
/// another tolerance, never another rule: the sidecar, the router, `vigil attn-select` and the
/// training data (`vigil_tools.dataset`) all match this way (`golden/robot_match.json` holds
/// cases both languages check).
pub const ROBOT_STATE_TOLERANCE_NS: u64 = 50_000_000;

/// An integer code that names no variant of its enum.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown {kind} code {code}")]
pub struct UnknownCode {
    pub kind: &'static str,
    pub code: u32,
}

impl Common {
    /// A common block stamped with this contract's schema version.
    pub fn new(source: Source, episode: u64, step: u64, attempt: u32) -> Self {
        Common {
            schema_version: SCHEMA_VERSION,
            source: source.into(),
            episode,
            step,
            attempt,
            ..Default::default()
        }
    }
}
