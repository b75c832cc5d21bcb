//! vigil's MCAP log: the one file a run leaves behind, and the contract every offline tool reads.
//!
//! Data flows `vigil record`'s subscriber loop → a bounded queue → the [`recorder`] thread,
//! which validates each frame, applies the tensor policy (per-role means every step, full
//! tensors always or in a [`flight_recorder`] window around triggers), encodes it with the
//! [`codec`] and hands it to the [`writer`] (chunked MCAP, timed flushes, rotation, `finish()` at
//! the end). The
//! [`reader`] streams a file back in log-time order — through the index when the summary is
//! there, linearly when a killed writer left none — checks every channel's contract version,
//! and rewrites damaged files.
//!
//! Topics are the service names without `<prefix>/<robot>`: `/base/hidden/16`,
//! `/shared/decision`; derived channels add a suffix (`/base/hidden_pooled/16`,
//! `/base/attention_map/camera0`), and the recorder's own channels live under `/vigil/`.
//! Every channel is protobuf with the descriptor set [`DESCRIPTOR_SET`] as its schema and
//! carries [`meta`] keys naming the ipc-schemas type and schema version.

mod chunks;
pub mod codec;
pub mod encoders;
pub mod flight_recorder;
pub mod payload;
pub mod pooled;
pub mod reader;
pub mod recorder;
pub mod sections;
pub mod stats;
pub mod writer;

use std::collections::BTreeMap;

use ipc_schemas::{Signal, Source, SCHEMA_VERSION};

/// Types generated from the `.proto` files by prost (see build.rs).
pub mod pb {
    #![allow(clippy::all, missing_docs)]
    include!(concat!(env!("OUT_DIR"), "/vigil.v1.rs"));

    /// Foxglove's well-known schemas.
    pub mod foxglove {
        #![allow(clippy::all, missing_docs)]
        include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
    }
}

/// The protobuf FileDescriptorSet of every schema (vigil.v1, foxglove, google.protobuf).
pub const DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/vigil_log.fds"));

/// MCAP header profile of vigil's logs.
pub const PROFILE: &str = "vigil";
/// Version of the log layout (topics, channel kinds, metadata records) this build writes.
pub const LOG_FORMAT: &str = "vigil.log/1";

/// Metadata keys and record names.
pub mod meta {
    /// Channel: ipc-schemas type name of the frame's header.
    pub const TYPE_NAME: &str = "vigil.type_name";
    /// Channel: contract schema version of the frames.
    pub const SCHEMA_VERSION: &str = "vigil.schema_version";
    /// Channel: one of the [`super::ChannelKind`] names.
    pub const KIND: &str = "vigil.kind";
    /// Channel: the signal.
    pub const SIGNAL: &str = "vigil.signal";
    /// Channel: the iceoryx2 service recorded.
    pub const SERVICE: &str = "vigil.service";
    /// Channel and run record: the log layout version.
    pub const LOG_FORMAT: &str = "vigil.log_format";
    /// Metadata record written first: how the run was recorded.
    pub const RUN: &str = "vigil.run";
    /// Metadata record written when a model id is first seen on a source.
    pub const MODEL: &str = "vigil.model";
    /// Run record of a derived log (`vigil replay --out`): the base VLA `model_id`s its results
    /// were scored for, comma-separated hex.
    pub const MODEL_IDS: &str = "model_ids";
}

/// What a channel carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ChannelKind {
    /// Whole frames of a signal (`vigil.v1.<Name>Frame`).
    Frame(Signal),
    /// Per-role hidden-state means (`vigil.v1.PooledHidden`).
    Pooled,
    /// One camera of an attention map (`foxglove.RawImage`, 32FC1).
    Image,
    /// The recorder's counters (`vigil.v1.RecorderStats`).
    Stats,
    /// Frames that failed validation (`vigil.v1.RejectedFrame`).
    Rejects,
    /// Log lines (`foxglove.Log`).
    Log,
    /// Per-stage latency percentiles decoded from `stats` (`vigil.v1.StageLatency`).
    Latency,
}

impl ChannelKind {
    pub fn name(self) -> &'static str {
        match self {
            ChannelKind::Frame(_) => "frame",
            ChannelKind::Pooled => "pooled",
            ChannelKind::Image => "image",
            ChannelKind::Stats => "stats",
            ChannelKind::Rejects => "rejects",
            ChannelKind::Log => "log",
            ChannelKind::Latency => "latency",
        }
    }
}

/// A channel to create in a log.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChannelSpec {
    pub topic: String,
    pub schema: String,
    pub metadata: BTreeMap<String, String>,
}

impl ChannelSpec {
    /// The channel of `kind` under `topic`; frame-derived kinds name their signal's header type.
    pub fn new(topic: String, kind: ChannelKind, signal: Option<Signal>, service: &str) -> Self {
        let schema = match kind {
            ChannelKind::Frame(s) => format!("vigil.v1.{}", ipc_schemas::proto::frame_message(s)),
            ChannelKind::Pooled => "vigil.v1.PooledHidden".to_string(),
            ChannelKind::Image => "foxglove.RawImage".to_string(),
            ChannelKind::Stats => "vigil.v1.RecorderStats".to_string(),
            ChannelKind::Rejects => "vigil.v1.RejectedFrame".to_string(),
            ChannelKind::Log => "foxglove.Log".to_string(),
            ChannelKind::Latency => "vigil.v1.StageLatency".to_string(),
        };
        let mut metadata = BTreeMap::new();
        metadata.insert(meta::KIND.to_string(), kind.name().to_string());
        metadata.insert(meta::LOG_FORMAT.to_string(), LOG_FORMAT.to_string());
        if let Some(s) = signal {
            metadata.insert(meta::SIGNAL.to_string(), s.as_str().to_string());
            metadata.insert(
                meta::TYPE_NAME.to_string(),
                s.header_type_name().to_string(),
            );
            metadata.insert(meta::SCHEMA_VERSION.to_string(), SCHEMA_VERSION.to_string());
        }
        if !service.is_empty() {
            metadata.insert(meta::SERVICE.to_string(), service.to_string());
        }
        ChannelSpec {
            topic,
            schema,
            metadata,
        }
    }
}

/// The topic of a signal's frames: `/<source|shared>/<signal>[/<layer>]`.
pub fn topic(signal: Signal, source: Option<Source>, layer: Option<u32>) -> String {
    let seg = source.map_or(ipc_schemas::service::SHARED_SEGMENT, Source::as_str);
    match layer {
        Some(l) => format!("/{seg}/{}/{l}", signal.as_str()),
        None => format!("/{seg}/{}", signal.as_str()),
    }
}

/// Topic of the per-role means of a `hidden` service.
pub fn pooled_topic(source: Option<Source>, layer: Option<u32>) -> String {
    let seg = source.map_or(ipc_schemas::service::SHARED_SEGMENT, Source::as_str);
    format!("/{seg}/hidden_pooled/{}", layer.unwrap_or(0))
}

/// Topic of one camera's attention map image.
pub fn image_topic(source: Option<Source>, camera: u32) -> String {
    format!(
        "{}/camera{camera}",
        topic(Signal::AttentionMap, source, None)
    )
}

pub const STATS_TOPIC: &str = "/vigil/recorder";
pub const REJECTS_TOPIC: &str = "/vigil/rejects";
pub const LOG_TOPIC: &str = "/vigil/log";
