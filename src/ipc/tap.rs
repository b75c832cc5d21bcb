//! Signal-agnostic taps: publish or receive any signal as raw bytes, for tools and tests.
//!
//! The monitors use the typed ports of [`crate::ipc::ports`] directly. Tools that handle every
//! signal alike (`vigil ipc send`/`echo`, `vigil inspect`, `vigil record`) go through
//! [`AnyPublisher`] and [`AnySubscriber`], which erase the header type; [`FrameRecord`] is the
//! JSON-lines form of a frame they print, with the validation verdict. A raw send keeps the
//! header exactly as given — `payload_len` included — so tools can publish deliberately broken
//! frames.

use iceoryx2::prelude::*;
use ipc_schemas::*;
use serde::{Deserialize, Serialize};

use crate::ipc::ports::{
    PortError, ReceiveError, SendError, SignalPublisher, SignalSubscriber, WaitError, Wakeups,
};

/// A frame as printed by the tools: one JSON object per line.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameRecord {
    pub signal: String,
    pub service: String,
    pub header_hex: String,
    pub payload_len: usize,
    pub payload_hex: String,
    /// Validation verdict, when the tool validated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub valid: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error_kind: Option<String>,
    /// Index of the listener wake-up during which the frame was received.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wake: Option<u64>,
}

impl FrameRecord {
    pub fn new(signal: Signal, service: &str, header: &[u8], payload: &[u8]) -> Self {
        FrameRecord {
            signal: signal.as_str().to_string(),
            service: service.to_string(),
            header_hex: hex::encode(header),
            payload_len: payload.len(),
            payload_hex: hex::encode(payload),
            valid: None,
            error: None,
            error_kind: None,
            wake: None,
        }
    }

    /// Records the verdict of validating the frame.
    pub fn with_verdict(mut self, verdict: Result<(), FrameError>) -> Self {
        self.valid = Some(verdict.is_ok());
        if let Err(e) = verdict {
            self.error = Some(e.to_string());
            self.error_kind = Some(e.kind().to_string());
        }
        self
    }
}

/// A publisher of some signal, header type erased.
pub trait AnyPublisher {
    fn signal(&self) -> Signal;
    fn service(&self) -> &str;
    /// Sends raw header bytes (exactly the header's size, sent as they are) and payload.
    fn send_raw(&self, header: &[u8], payload: &[u8]) -> Result<usize, TapError>;
    /// See [`SignalPublisher::update_connections`].
    fn update_connections(&self) -> Result<(), SendError>;
    /// See [`SignalPublisher::wait_for_subscribers`].
    fn wait_for_subscribers(
        &self,
        node: &Node<ipc::Service>,
        names: &[String],
        timeout: core::time::Duration,
    ) -> Result<(), WaitError>;
    /// See [`SignalPublisher::has_subscriber`].
    fn has_subscriber(&self, name: &str) -> bool;
}

/// What [`AnySubscriber::drain_from`] calls per sample: publisher id, header bytes, payload.
pub type FromFn<'a> = dyn FnMut(u128, &[u8], &[u8]) + 'a;

/// A subscriber of some signal, header type erased.
pub trait AnySubscriber {
    fn signal(&self) -> Signal;
    fn service(&self) -> &str;
    fn listener(&self) -> &iceoryx2::port::listener::Listener<ipc::Service>;
    fn drain_events(&self) -> Wakeups;
    fn update_connections(&self) -> Result<(), ReceiveError>;
    /// Whether a sample is waiting, without taking it.
    fn has_samples(&self) -> Result<bool, ReceiveError>;
    /// Calls `f(header bytes, payload)` for pending samples, in place, at most `max` of them (a
    /// consumer slower than its publisher must not spin here forever); returns the count.
    fn drain(&self, max: usize, f: &mut dyn FnMut(&[u8], &[u8])) -> Result<usize, ReceiveError> {
        self.drain_from(max, &mut |_, h, p| f(h, p))
    }
    /// [`AnySubscriber::drain`] with the sending publisher's id first.
    fn drain_from(&self, max: usize, f: &mut FromFn<'_>) -> Result<usize, ReceiveError>;
    /// See [`SignalSubscriber::publishers`].
    fn publishers(&self, f: &mut dyn FnMut(u128, &iceoryx2::identifiers::UniqueNodeId));
}

/// Errors of the erased ports.
#[derive(Debug, thiserror::Error)]
pub enum TapError {
    #[error("{signal} header must be {expected} bytes, got {got}")]
    HeaderSize {
        signal: &'static str,
        expected: usize,
        got: usize,
    },
    #[error(transparent)]
    Send(#[from] SendError),
}

impl<H: SignalHeader> AnyPublisher for SignalPublisher<H> {
    fn signal(&self) -> Signal {
        H::SIGNAL
    }
    fn service(&self) -> &str {
        self.name()
    }
    fn send_raw(&self, header: &[u8], payload: &[u8]) -> Result<usize, TapError> {
        let h: H = bytemuck::try_pod_read_unaligned(header).map_err(|_| TapError::HeaderSize {
            signal: H::SIGNAL.as_str(),
            expected: core::mem::size_of::<H>(),
            got: header.len(),
        })?;
        Ok(self.send_verbatim(&h, payload)?)
    }
    fn update_connections(&self) -> Result<(), SendError> {
        SignalPublisher::update_connections(self)
    }
    fn wait_for_subscribers(
        &self,
        node: &Node<ipc::Service>,
        names: &[String],
        timeout: core::time::Duration,
    ) -> Result<(), WaitError> {
        SignalPublisher::wait_for_subscribers(self, node, names, timeout)
    }
    fn has_subscriber(&self, name: &str) -> bool {
        SignalPublisher::has_subscriber(self, name)
    }
}

impl<H: SignalHeader> AnySubscriber for SignalSubscriber<H> {
    fn signal(&self) -> Signal {
        H::SIGNAL
    }
    fn service(&self) -> &str {
        self.name()
    }
    fn listener(&self) -> &iceoryx2::port::listener::Listener<ipc::Service> {
        SignalSubscriber::listener(self)
    }
    fn drain_events(&self) -> Wakeups {
        SignalSubscriber::drain_events(self)
    }
    fn update_connections(&self) -> Result<(), ReceiveError> {
        SignalSubscriber::update_connections(self)
    }
    fn has_samples(&self) -> Result<bool, ReceiveError> {
        SignalSubscriber::has_samples(self)
    }
    fn drain_from(&self, max: usize, f: &mut FromFn<'_>) -> Result<usize, ReceiveError> {
        let mut n = 0;
        while n < max {
            let Some(sample) = self.receive()? else { break };
            f(
                sample.origin(),
                bytemuck::bytes_of(sample.header()),
                sample.payload(),
            );
            n += 1;
        }
        Ok(n)
    }
    fn publishers(&self, f: &mut dyn FnMut(u128, &iceoryx2::identifiers::UniqueNodeId)) {
        SignalSubscriber::publishers(self, f)
    }
}

/// Calls `$body` with `$H` bound to the header type of `$signal`.
macro_rules! with_header {
    ($signal:expr, $H:ident => $body:expr) => {
        match $signal {
            Signal::Hidden => {
                type $H = HiddenHeader;
                $body
            }
            Signal::KVis => {
                type $H = KVisHeader;
                $body
            }
            Signal::QAct => {
                type $H = QActHeader;
                $body
            }
            Signal::Action => {
                type $H = ActionHeader;
                $body
            }
            Signal::Context => {
                type $H = ContextHeader;
                $body
            }
            Signal::RobotState => {
                type $H = RobotStateHeader;
                $body
            }
            Signal::Episode => {
                type $H = EpisodeHeader;
                $body
            }
            Signal::Operator => {
                type $H = OperatorHeader;
                $body
            }
            Signal::Monitor => {
                type $H = MonitorHeader;
                $body
            }
            Signal::AttentionMap => {
                type $H = AttentionMapHeader;
                $body
            }
            Signal::Command => {
                type $H = CommandHeader;
                $body
            }
            Signal::Decision => {
                type $H = DecisionHeader;
                $body
            }
            Signal::Rerun => {
                type $H = RerunHeader;
                $body
            }
            Signal::Stats => {
                type $H = StatsHeader;
                $body
            }
            Signal::Truth => {
                type $H = TruthHeader;
                $body
            }
            Signal::Trace => {
                type $H = TraceHeader;
                $body
            }
        }
    };
}

/// Opens a publisher of `signal` on `service` with a static slice of `max_payload` bytes.
pub fn open_publisher(
    node: &Node<ipc::Service>,
    signal: Signal,
    service: &str,
    max_payload: usize,
) -> Result<Box<dyn AnyPublisher>, PortError> {
    with_header!(signal, H => Ok(Box::new(SignalPublisher::<H>::open(node, service, max_payload)?)))
}

/// Opens a subscriber of `signal` on `service` whose port is named `port_name`.
pub fn open_subscriber(
    node: &Node<ipc::Service>,
    signal: Signal,
    service: &str,
    port_name: &str,
) -> Result<Box<dyn AnySubscriber>, PortError> {
    with_header!(signal, H => Ok(Box::new(SignalSubscriber::<H>::open_named(node, service, port_name)?)))
}

/// One publisher's preallocated data segment.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Segment {
    /// iceoryx2's id of the publisher; its data segment file ends in `_<id>.data`.
    pub publisher_id: u128,
    /// Samples the segment holds (`Qos::samples_per_publisher`).
    pub samples: usize,
    /// Payload capacity of each sample, bytes.
    pub max_payload: usize,
    /// Apparent size of the segment's file under /dev/shm, when it was found.
    pub file_bytes: Option<u64>,
}

/// The data segments of every publisher of `signal`'s service `service` (opened with the
/// contract's QoS to read its dynamic configuration).
pub fn segments(
    node: &Node<ipc::Service>,
    config: &Config,
    signal: Signal,
    service: &str,
) -> Result<Vec<Segment>, PortError> {
    let mut found = Vec::new();
    with_header!(signal, H => {
        let factory = ipc_schemas::service::open_pubsub::<H>(node, service)?;
        factory.dynamic_config().list_publishers(|p| {
            found.push(Segment {
                publisher_id: p.publisher_id.value(),
                samples: p.number_of_samples,
                max_payload: p.max_slice_len * ipc_schemas::service::PAYLOAD_ALIGNMENT,
                file_bytes: None,
            });
            CallbackProgression::Continue
        });
    });
    let prefix = config.global.prefix.to_string();
    let files: Vec<(String, u64)> = std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(Result::ok)
                .filter_map(|e| {
                    let name = e.file_name().to_string_lossy().into_owned();
                    let len = e.metadata().ok()?.len();
                    name.starts_with(&prefix).then_some((name, len))
                })
                .collect()
        })
        .unwrap_or_default();
    for s in &mut found {
        let suffix = format!("_{}.data", s.publisher_id);
        s.file_bytes = files
            .iter()
            .find(|(n, _)| n.ends_with(&suffix))
            .map(|&(_, len)| len);
    }
    Ok(found)
}
