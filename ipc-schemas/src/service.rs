//! Services: names, quality of service, and the one place where ports are opened.
//!
//! A signal is a publish-subscribe service with a slice of 64-byte [`PayloadBlock`]s as payload
//! (its byte length in `Common::payload_len`) and its header as the iceoryx2 user header, plus an event service of the same name on which every publisher
//! notifies after each send, so subscribers sleep until data arrives. Names follow
//! `<prefix>/<robot>/<source>/<signal>[/<layer>]`; robot-wide services (`robot_state`,
//! `episode`, `operator`, `command`, `decision`, `stats`) use the source segment `shared`.
//! Both sides must ask for the same QoS or opening fails, so it is defined here once (and
//! rendered into the Python mirror).

use core::fmt::Debug;

use iceoryx2::port::event_id::EventId;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event as event_factory, publish_subscribe as ps_factory};

use crate::codes::Source;
use crate::layout::Contract;
use crate::records::*;
use crate::vla::*;

/// Source segment of robot-wide services.
pub const SHARED_SEGMENT: &str = "shared";
/// Alignment of every payload: a cache line, which also aligns f32, i32 and u64 sections.
pub const PAYLOAD_ALIGNMENT: usize = 64;

/// The element of every payload slice: one cache line of bytes.
///
/// iceoryx2 reserves `align(element size, payload alignment)` bytes per element, so a `[u8]`
/// payload aligned to 64 would reserve 64 bytes for every byte. A 64-byte, 64-aligned element
/// keeps the payload aligned to a cache line and reserves exactly what it holds: a payload of
/// `len` bytes is `len.div_ceil(64)` blocks, `len` is `Common::payload_len`, and the bytes after
/// it in the last block are padding (zero when vigil publishes).
#[repr(C)]
#[repr(align(64))]
#[derive(Clone, Copy, Debug, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable, ZeroCopySend)]
#[type_name("vigil::PayloadBlock/v4")]
pub struct PayloadBlock(pub [u8; PAYLOAD_ALIGNMENT]);

/// The iceoryx2 type name of [`PayloadBlock`] (the same literal as its `type_name` attribute;
/// a Python test opens a Rust-created service with it, so a mismatch cannot go unnoticed).
pub const PAYLOAD_BLOCK_TYPE_NAME: &str = "vigil::PayloadBlock/v4";

impl Default for PayloadBlock {
    fn default() -> Self {
        bytemuck::Zeroable::zeroed()
    }
}

const _: () = assert!(core::mem::size_of::<PayloadBlock>() == PAYLOAD_ALIGNMENT);
const _: () = assert!(core::mem::align_of::<PayloadBlock>() == PAYLOAD_ALIGNMENT);

/// Blocks that hold a payload of `len` bytes.
pub const fn blocks_for(len: usize) -> usize {
    len.div_ceil(PAYLOAD_ALIGNMENT)
}

/// The payload bytes of a received slice: the first `payload_len` bytes when the slice has
/// exactly the blocks that length needs, else every byte of the slice — which then fails the
/// length check of validation, so a lying `payload_len` is rejected, never trusted.
pub fn payload_bytes(blocks: &[PayloadBlock], payload_len: u64) -> &[u8] {
    let bytes: &[u8] = bytemuck::cast_slice(blocks);
    match usize::try_from(payload_len) {
        Ok(len) if blocks_for(len) == blocks.len() => &bytes[..len],
        _ => bytes,
    }
}
/// Event id notified after each send.
pub const EVENT_SENT: usize = 1;
/// Event id a listener receives when a notifier's process died (dead-node detection).
pub const EVENT_NOTIFIER_DEAD: usize = 2;
/// Event id a listener receives when a notifier is created.
pub const EVENT_NOTIFIER_CREATED: usize = 3;
/// Event id a listener receives when a notifier is dropped.
pub const EVENT_NOTIFIER_DROPPED: usize = 4;

/// Whether a service belongs to one source or to the robot.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scope {
    PerSource,
    Shared,
}

/// Quality of service of one signal. Publisher-side values (`max_loaned_samples`) are used by
/// [`publisher_builder`]; the rest define the service.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Qos {
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
    pub history_size: usize,
    pub subscriber_max_buffer_size: usize,
    pub subscriber_max_borrowed_samples: usize,
    pub max_loaned_samples: usize,
    pub max_listeners: usize,
}

impl Qos {
    /// Samples iceoryx2 preallocates in each publisher's data segment: every subscriber may
    /// hold a full buffer and its borrowed samples at once, plus the kept history and the
    /// publisher's own loans.
    pub const fn samples_per_publisher(&self) -> usize {
        self.max_subscribers
            * (self.subscriber_max_buffer_size + self.subscriber_max_borrowed_samples)
            + self.history_size
            + self.max_loaned_samples
    }

    /// Bytes one publisher's data segment needs for frames of up to `max_payload` bytes with a
    /// `header_size`-byte user header: [`Qos::samples_per_publisher`] chunks, each iceoryx2's
    /// own sample header ([`IOX2_SAMPLE_HEADER_BYTES`]) and the user header padded to a block,
    /// then the payload's blocks (at least one).
    pub const fn segment_bytes(&self, header_size: usize, max_payload: usize) -> usize {
        let headers = (IOX2_SAMPLE_HEADER_BYTES + header_size).div_ceil(PAYLOAD_ALIGNMENT);
        let blocks = if max_payload == 0 {
            1
        } else {
            blocks_for(max_payload)
        };
        (headers + blocks) * PAYLOAD_ALIGNMENT * self.samples_per_publisher()
    }
}

/// iceoryx2 0.10's own per-sample header on 64-bit Linux (node id, publisher id, element count,
/// payload offset); the user header follows it at its alignment (8 for every vigil header).
pub const IOX2_SAMPLE_HEADER_BYTES: usize = 48;

/// Big tensors (`hidden`, `k_vis`, `q_act`): a few subscribers (a sidecar, the recorder, a
/// tool) with buffers deep enough for a burst of steps while one of them writes to disk. Every
/// extra subscriber costs (buffer + borrowed) full frames of shared memory per publisher.
const TENSOR_QOS: Qos = Qos {
    max_publishers: 1,
    max_subscribers: 4,
    max_nodes: 8,
    history_size: 0,
    subscriber_max_buffer_size: 8,
    subscriber_max_borrowed_samples: 2,
    max_loaned_samples: 2,
    max_listeners: 4,
};

/// Small frames: room for every vigil process and a few tools, and for a receiver that falls
/// 32 frames behind (160 ms at 200 Hz) before the oldest is dropped — results and decisions
/// are what the log is for.
const SIGNAL_QOS: Qos = Qos {
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 12,
    history_size: 0,
    subscriber_max_buffer_size: 32,
    subscriber_max_borrowed_samples: 2,
    max_loaned_samples: 2,
    max_listeners: 8,
};

/// `robot_state`: a controller reports at up to 1 kHz, and a state dropped while a receiver
/// was descheduled would change which state a step is matched to (the latest at or before its
/// capture): room for a quarter second of it.
const ROBOT_STATE_QOS: Qos = Qos {
    subscriber_max_buffer_size: 256,
    ..SIGNAL_QOS
};

const LATCHED_QOS: Qos = Qos {
    history_size: 1,
    ..SIGNAL_QOS
};

macro_rules! signals {
    ($( $(#[doc = $d:literal])* $v:ident = $name:literal, $header:ty, $scope:ident, layered = $layered:literal, $qos:expr; )*) => {
        /// Every service of the contract.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum Signal { $( $(#[doc = $d])* $v, )* }

        impl Signal {
            /// All signals, in contract order.
            pub const ALL: &'static [Signal] = &[$(Signal::$v),*];

            /// The `<signal>` segment of the service name.
            pub const fn as_str(self) -> &'static str {
                match self { $( Signal::$v => $name, )* }
            }

            /// Parses the `<signal>` segment.
            pub fn from_name(name: &str) -> Option<Signal> {
                match name { $( $name => Some(Signal::$v), )* _ => None }
            }

            pub const fn scope(self) -> Scope {
                match self { $( Signal::$v => Scope::$scope, )* }
            }

            /// Whether the name ends in `/<layer>`.
            pub const fn layered(self) -> bool {
                match self { $( Signal::$v => $layered, )* }
            }

            pub const fn qos(self) -> Qos {
                match self { $( Signal::$v => $qos, )* }
            }

            /// iceoryx2 type name of the header.
            pub fn header_type_name(self) -> &'static str {
                match self { $( Signal::$v => <$header as Contract>::TYPE_NAME, )* }
            }

            /// Size of the header in bytes.
            pub fn header_size(self) -> usize {
                match self { $( Signal::$v => core::mem::size_of::<$header>(), )* }
            }
        }

        $(impl SignalHeader for $header {
            const SIGNAL: Signal = Signal::$v;
            fn common(&self) -> &Common { &self.common }
            fn common_mut(&mut self) -> &mut Common { &mut self.common }
        })*
    };
}

signals! {
    /// Hidden states of one layer.
    Hidden = "hidden", HiddenHeader, PerSource, layered = true, TENSOR_QOS;
    /// Visual keys of one layer.
    KVis = "k_vis", KVisHeader, PerSource, layered = true, TENSOR_QOS;
    /// Emitting action queries of one layer.
    QAct = "q_act", QActHeader, PerSource, layered = true, TENSOR_QOS;
    /// The action chunk.
    Action = "action", ActionHeader, PerSource, layered = false, SIGNAL_QOS;
    /// Decoding and camera context (keeps the last sample for late subscribers).
    Context = "context", ContextHeader, PerSource, layered = false, LATCHED_QOS;
    /// Robot controller state.
    RobotState = "robot_state", RobotStateHeader, Shared, layered = false, ROBOT_STATE_QOS;
    /// Episode start/end (keeps the last sample).
    Episode = "episode", EpisodeHeader, Shared, layered = false, LATCHED_QOS;
    /// Operator commands.
    Operator = "operator", OperatorHeader, Shared, layered = false, SIGNAL_QOS;
    /// Monitor results.
    Monitor = "monitor", MonitorHeader, PerSource, layered = false, SIGNAL_QOS;
    /// Attention maps.
    AttentionMap = "attention_map", AttentionMapHeader, PerSource, layered = false, SIGNAL_QOS;
    /// Approved commands to the robot controller.
    Command = "command", CommandHeader, Shared, layered = false, SIGNAL_QOS;
    /// Router decisions.
    Decision = "decision", DecisionHeader, Shared, layered = false, SIGNAL_QOS;
    /// Re-run requests to one source.
    Rerun = "rerun", RerunHeader, PerSource, layered = false, SIGNAL_QOS;
    /// Periodic statistics from every process (one publisher per process).
    Stats = "stats", StatsHeader, Shared, layered = false, Qos { max_publishers: 8, ..SIGNAL_QOS };
    /// Simulator ground truth.
    Truth = "truth", TruthHeader, PerSource, layered = false, SIGNAL_QOS;
    /// Predicted 2D traces (later).
    Trace = "trace", TraceHeader, PerSource, layered = false, SIGNAL_QOS;
}

impl Signal {
    /// The deepest subscriber buffer of any signal: a drain of this many samples empties a
    /// subscriber that is not being refilled.
    pub const MAX_SUBSCRIBER_BUFFER: usize = {
        let mut max = 0;
        let mut i = 0;
        while i < Signal::ALL.len() {
            let b = Signal::ALL[i].qos().subscriber_max_buffer_size;
            if b > max {
                max = b;
            }
            i += 1;
        }
        max
    };
}

/// A header type bound to its signal.
pub trait SignalHeader:
    Contract + bytemuck::Pod + ZeroCopySend + Debug + Default + Send + 'static
{
    const SIGNAL: Signal;
    fn common(&self) -> &Common;
    fn common_mut(&mut self) -> &mut Common;
}

/// Errors building a service name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NameError {
    #[error("{segment} segment {value:?} must be 1-64 characters of [A-Za-z0-9_.-]")]
    BadSegment {
        segment: &'static str,
        value: String,
    },
    #[error("signal {0} needs a layer")]
    MissingLayer(&'static str),
    #[error("signal {0} takes no layer")]
    UnexpectedLayer(&'static str),
    #[error("signal {0} is robot-wide and takes no source")]
    SharedHasNoSource(&'static str),
    #[error("signal {0} needs a model source (base or strong)")]
    MissingSource(&'static str),
}

fn check_segment(segment: &'static str, value: &str) -> Result<(), NameError> {
    let ok = !value.is_empty()
        && value.len() <= 64
        && value
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.');
    if ok {
        Ok(())
    } else {
        Err(NameError::BadSegment {
            segment,
            value: value.to_string(),
        })
    }
}

/// Builds `<prefix>/<robot>/<source>/<signal>[/<layer>]`. `source` must be `None` exactly for
/// robot-wide signals; `layer` must be given exactly for layered ones.
pub fn service_name(
    prefix: &str,
    robot: &str,
    source: Option<Source>,
    signal: Signal,
    layer: Option<u32>,
) -> Result<String, NameError> {
    check_segment("prefix", prefix)?;
    check_segment("robot", robot)?;
    let source_segment = match (signal.scope(), source) {
        (Scope::Shared, None) => SHARED_SEGMENT,
        (Scope::Shared, Some(_)) => return Err(NameError::SharedHasNoSource(signal.as_str())),
        (Scope::PerSource, Some(s @ (Source::Base | Source::Strong))) => s.as_str(),
        (Scope::PerSource, _) => return Err(NameError::MissingSource(signal.as_str())),
    };
    let name = match (signal.layered(), layer) {
        (true, Some(l)) => format!("{prefix}/{robot}/{source_segment}/{}/{l}", signal.as_str()),
        (false, None) => format!("{prefix}/{robot}/{source_segment}/{}", signal.as_str()),
        (true, None) => return Err(NameError::MissingLayer(signal.as_str())),
        (false, Some(_)) => return Err(NameError::UnexpectedLayer(signal.as_str())),
    };
    Ok(name)
}

/// The parts of a contract service name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NameParts<'a> {
    pub prefix: &'a str,
    pub robot: &'a str,
    /// `None` for robot-wide services.
    pub source: Option<Source>,
    pub signal: Signal,
    pub layer: Option<u32>,
}

/// Splits a service name built by [`service_name`]; `None` for any other name.
pub fn parse_service_name(name: &str) -> Option<NameParts<'_>> {
    let mut parts = name.split('/');
    let (prefix, robot, segment, signal) =
        (parts.next()?, parts.next()?, parts.next()?, parts.next()?);
    let layer = parts
        .next()
        .map(|l| l.parse::<u32>().ok())
        .map_or(Some(None), |l| l.map(Some))?;
    if parts.next().is_some() {
        return None;
    }
    let signal = Signal::from_name(signal)?;
    let source = match segment {
        SHARED_SEGMENT => None,
        s => Some(Source::from_name(s).filter(|s| *s != Source::None)?),
    };
    let parsed = NameParts {
        prefix,
        robot,
        source,
        signal,
        layer,
    };
    (service_name(prefix, robot, source, signal, layer).ok()? == name).then_some(parsed)
}

/// The publish-subscribe port factory of a signal.
pub type PubSubFactory<H> = ps_factory::PortFactory<ipc::Service, [PayloadBlock], H>;
/// The event port factory of a signal.
pub type EventFactory = event_factory::PortFactory<ipc::Service>;

/// Errors opening a signal's services.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    #[error("invalid service name {name:?}: {reason}")]
    Name { name: String, reason: String },
    #[error("cannot open publish-subscribe service {name:?}: {source}")]
    PubSub {
        name: String,
        source: iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError,
    },
    #[error("cannot open event service {name:?}: {source}")]
    Event {
        name: String,
        source: iceoryx2::service::builder::event::EventOpenOrCreateError,
    },
}

fn iox_name(name: &str) -> Result<ServiceName, OpenError> {
    ServiceName::new(name).map_err(|e| OpenError::Name {
        name: name.to_string(),
        reason: format!("{e:?}"),
    })
}

/// Opens (or creates) the publish-subscribe service of `H`'s signal with the contract's QoS.
pub fn open_pubsub<H: SignalHeader>(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<PubSubFactory<H>, OpenError> {
    let qos = H::SIGNAL.qos();
    let alignment = Alignment::new(PAYLOAD_ALIGNMENT).ok_or_else(|| OpenError::Name {
        name: name.to_string(),
        reason: "payload alignment is not a power of two".into(),
    })?;
    node.service_builder(&iox_name(name)?)
        .publish_subscribe::<[PayloadBlock]>()
        .user_header::<H>()
        .payload_alignment(alignment)
        .enable_safe_overflow(true)
        .max_publishers(qos.max_publishers)
        .max_subscribers(qos.max_subscribers)
        .max_nodes(qos.max_nodes)
        .history_size(qos.history_size)
        .subscriber_max_buffer_size(qos.subscriber_max_buffer_size)
        .subscriber_max_borrowed_samples(qos.subscriber_max_borrowed_samples)
        .open_or_create()
        .map_err(|source| OpenError::PubSub {
            name: name.to_string(),
            source,
        })
}

/// Opens (or creates) the event service that accompanies a signal.
pub fn open_event(
    node: &Node<ipc::Service>,
    name: &str,
    signal: Signal,
) -> Result<EventFactory, OpenError> {
    let qos = signal.qos();
    node.service_builder(&iox_name(name)?)
        .event()
        .max_notifiers(qos.max_publishers)
        .max_listeners(qos.max_listeners)
        .max_nodes(qos.max_nodes)
        .notifier_dead_event(EventId::new(EVENT_NOTIFIER_DEAD))
        .notifier_created_event(EventId::new(EVENT_NOTIFIER_CREATED))
        .notifier_dropped_event(EventId::new(EVENT_NOTIFIER_DROPPED))
        .open_or_create()
        .map_err(|source| OpenError::Event {
            name: name.to_string(),
            source,
        })
}

/// A publisher builder with the contract's publisher-side QoS and a static slice of
/// `max_payload_bytes` (size it from the profile: growing reallocations can drop samples).
pub fn publisher_builder<H: SignalHeader>(
    factory: &PubSubFactory<H>,
    max_payload_bytes: usize,
) -> iceoryx2::service::port_factory::publisher::PortFactoryPublisher<
    '_,
    ipc::Service,
    [PayloadBlock],
    H,
> {
    factory
        .publisher_builder()
        .max_loaned_samples(H::SIGNAL.qos().max_loaned_samples)
        .initial_max_slice_len(blocks_for(max_payload_bytes).max(1))
        .allocation_strategy(AllocationStrategy::Static)
}
