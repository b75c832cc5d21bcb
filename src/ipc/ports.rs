//! Typed ports of one signal: a publisher that notifies after every send, a subscriber that
//! sleeps on the signal's listener.
//!
//! A [`SignalPublisher`] loans a sample from its preallocated data segment, writes the header
//! (stamping `Common::payload_len`) and the payload in place as 64-byte blocks, sends, and
//! notifies the signal's event service. A [`SignalSubscriber`] pairs a subscriber with a
//! listener, so a process sleeps in a `WaitSet` until data arrives; a [`Received`] sample
//! borrows shared memory in place and exposes the payload's `payload_len` bytes. Ports are
//! opened with the contract's QoS (`ipc_schemas::service`). Subscribers carry a port name
//! (their role, e.g. `vigil-record`) so a publisher can wait for the subscribers it must not
//! miss before its first send ([`SignalPublisher::wait_for_subscribers`]).

use core::time::Duration;
use std::time::Instant;

use iceoryx2::port::event_id::EventId;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::{ConnectionFailure, UpdateConnections};
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use ipc_schemas::service::{self, blocks_for, payload_bytes, PayloadBlock, PubSubFactory};
use ipc_schemas::SignalHeader;

/// Errors opening a port.
#[derive(Debug, thiserror::Error)]
pub enum PortError {
    #[error(transparent)]
    Open(#[from] service::OpenError),
    #[error("cannot create a publisher on {name:?}")]
    Publisher {
        name: String,
        #[source]
        source: iceoryx2::port::publisher::PublisherCreateError,
    },
    #[error("cannot create a subscriber on {name:?}")]
    Subscriber {
        name: String,
        #[source]
        source: iceoryx2::port::subscriber::SubscriberCreateError,
    },
    #[error("cannot create the notifier of {name:?}")]
    Notifier {
        name: String,
        #[source]
        source: iceoryx2::port::notifier::NotifierCreateError,
    },
    #[error("cannot create the listener of {name:?}")]
    Listener {
        name: String,
        #[source]
        source: iceoryx2::port::listener::ListenerCreateError,
    },
    #[error("invalid port name {name:?}")]
    PortName {
        name: String,
        #[source]
        source: SemanticStringError,
    },
}

/// Errors sending a frame.
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    #[error("payload of {len} bytes exceeds the publisher's {max} bytes")]
    TooLarge { len: usize, max: usize },
    #[error("cannot loan a sample on {name:?}")]
    Loan {
        name: String,
        #[source]
        source: iceoryx2::port::LoanError,
    },
    #[error("cannot send on {name:?}")]
    Send {
        name: String,
        #[source]
        source: iceoryx2::port::SendError,
    },
    #[error("sent on {name:?} but cannot notify")]
    Notify {
        name: String,
        #[source]
        source: iceoryx2::port::notifier::NotifierNotifyError,
    },
    #[error("cannot update the connections of {name:?}")]
    Connect {
        name: String,
        #[source]
        source: ConnectionFailure,
    },
}

/// Errors receiving a frame.
#[derive(Debug, thiserror::Error)]
pub enum ReceiveError {
    #[error("cannot receive on {name:?}")]
    Receive {
        name: String,
        #[source]
        source: iceoryx2::port::ReceiveError,
    },
    #[error("cannot update the connections of {name:?}")]
    Connect {
        name: String,
        #[source]
        source: ConnectionFailure,
    },
}

/// Why waiting for subscribers ended without them.
#[derive(Debug, thiserror::Error)]
pub enum WaitError {
    #[error("{name:?} has no subscriber named {missing:?} after {waited_ms} ms")]
    Timeout {
        name: String,
        missing: String,
        waited_ms: u128,
    },
    #[error("termination requested while waiting for subscribers")]
    Terminated,
}

/// A publisher of one signal that notifies the signal's listeners after every send.
pub struct SignalPublisher<H: SignalHeader> {
    name: String,
    max_payload: usize,
    publisher: Publisher<ipc::Service, [PayloadBlock], H>,
    notifier: Notifier<ipc::Service>,
    pubsub: PubSubFactory<H>,
    // Keep the event factory alive as long as the notifier.
    _event: service::EventFactory,
}

impl<H: SignalHeader> SignalPublisher<H> {
    /// Opens the signal's services and creates a publisher with a static slice of
    /// `max_payload` bytes. Fails if the signal already has its maximum of publishers.
    pub fn open(
        node: &Node<ipc::Service>,
        name: &str,
        max_payload: usize,
    ) -> Result<Self, PortError> {
        let pubsub = service::open_pubsub::<H>(node, name)?;
        let event = service::open_event(node, name, H::SIGNAL)?;
        let publisher = service::publisher_builder(&pubsub, max_payload)
            .create()
            .map_err(|source| PortError::Publisher {
                name: name.to_string(),
                source,
            })?;
        let notifier = event
            .notifier_builder()
            .default_event_id(EventId::new(service::EVENT_SENT))
            .create()
            .map_err(|source| PortError::Notifier {
                name: name.to_string(),
                source,
            })?;
        Ok(SignalPublisher {
            name: name.to_string(),
            max_payload: blocks_for(max_payload.max(1)) * service::PAYLOAD_ALIGNMENT,
            publisher,
            notifier,
            pubsub,
            _event: event,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The largest payload this publisher can send, bytes.
    pub fn max_payload(&self) -> usize {
        self.max_payload
    }

    /// Connects to subscribers that appeared since the last send, delivering the kept history
    /// (`context`, `episode`) to late joiners. iceoryx2 does this only on send, so a
    /// publisher of a latched signal that sends rarely calls it periodically.
    pub fn update_connections(&self) -> Result<(), SendError> {
        self.publisher
            .update_connections()
            .map_err(|source| SendError::Connect {
                name: self.name.clone(),
                source,
            })
    }

    /// Whether a subscriber whose port is named `name` is attached to the service.
    pub fn has_subscriber(&self, name: &str) -> bool {
        let mut found = false;
        self.pubsub.dynamic_config().list_subscribers(|s| {
            found = s.subscriber_name.as_str() == name;
            if found {
                CallbackProgression::Stop
            } else {
                CallbackProgression::Continue
            }
        });
        found
    }

    /// Waits until every subscriber named in `names` is attached (checked every millisecond,
    /// up to `timeout`), then connects to them, so the first frame reaches them: iceoryx2
    /// connects lazily, and a frame sent before a subscriber exists is lost to it.
    pub fn wait_for_subscribers(
        &self,
        node: &Node<ipc::Service>,
        names: &[String],
        timeout: Duration,
    ) -> Result<(), WaitError> {
        let start = Instant::now();
        for n in names {
            while !self.has_subscriber(n) {
                if start.elapsed() >= timeout {
                    return Err(WaitError::Timeout {
                        name: self.name.clone(),
                        missing: n.clone(),
                        waited_ms: start.elapsed().as_millis(),
                    });
                }
                let _ = node;
                if super::shutdown::sleep(Duration::from_millis(1)).is_err() {
                    return Err(WaitError::Terminated);
                }
            }
        }
        // A failure here only delays the connection to the next send, which connects again.
        let _ = self.update_connections();
        Ok(())
    }

    /// Sends `header` with a payload of `len` bytes that `fill` writes in place (the loaned
    /// memory is zeroed first), then notifies. Returns the number of subscribers reached.
    pub fn send_with(
        &self,
        header: &H,
        len: usize,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<usize, SendError> {
        self.check_len(len)?;
        let mut sample = self
            .publisher
            .loan_slice(blocks_for(len))
            .map_err(|source| SendError::Loan {
                name: self.name.clone(),
                source,
            })?;
        *sample.user_header_mut() = stamped(header, len);
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(sample.payload_mut());
        fill(&mut bytes[..len]);
        self.finish(sample.send())
    }

    /// Sends `header` with a copy of `payload` (the last block's padding zeroed), then notifies.
    pub fn send(&self, header: &H, payload: &[u8]) -> Result<usize, SendError> {
        self.send_verbatim(&stamped(header, payload.len()), payload)
    }

    /// [`SignalPublisher::send`] for the frames vigil's own processes produce. Debug builds
    /// (the test suite's) first run the contract's validation on the frame and panic if it
    /// fails: whatever vigil publishes must pass what every receiver — vigil's recorder,
    /// router and `inspect` among them — checks, and a process test then fails at the source.
    pub fn publish(&self, header: &H, payload: &[u8]) -> Result<usize, SendError> {
        let h = stamped(header, payload.len());
        debug_check(&h, payload);
        self.send_verbatim(&h, payload)
    }

    /// [`SignalPublisher::send_with`], checked like [`SignalPublisher::publish`].
    pub fn publish_with(
        &self,
        header: &H,
        len: usize,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<usize, SendError> {
        self.send_with(header, len, |bytes| {
            fill(bytes);
            debug_check(&stamped(header, len), bytes);
        })
    }

    /// [`SignalPublisher::send`] without stamping `payload_len`: the header goes out as given,
    /// so a tool can publish a frame whose length lies.
    pub fn send_verbatim(&self, header: &H, payload: &[u8]) -> Result<usize, SendError> {
        self.check_len(payload.len())?;
        let mut sample = self
            .publisher
            .loan_slice_uninit(blocks_for(payload.len()))
            .map_err(|source| SendError::Loan {
                name: self.name.clone(),
                source,
            })?;
        *sample.user_header_mut() = *header;
        let mut blocks = payload.chunks(service::PAYLOAD_ALIGNMENT);
        let sample = sample.write_from_fn(|_| {
            let mut block = PayloadBlock::default();
            if let Some(bytes) = blocks.next() {
                block.0[..bytes.len()].copy_from_slice(bytes);
            }
            block
        });
        self.finish(sample.send())
    }

    fn check_len(&self, len: usize) -> Result<(), SendError> {
        if len > self.max_payload {
            return Err(SendError::TooLarge {
                len,
                max: self.max_payload,
            });
        }
        Ok(())
    }

    fn finish(&self, sent: Result<usize, iceoryx2::port::SendError>) -> Result<usize, SendError> {
        let reached = sent.map_err(|source| SendError::Send {
            name: self.name.clone(),
            source,
        })?;
        self.notifier.notify().map_err(|source| SendError::Notify {
            name: self.name.clone(),
            source,
        })?;
        Ok(reached)
    }
}

/// Panics, in debug builds, when `h` and `payload` fail the contract's validation.
fn debug_check<H: SignalHeader>(h: &H, payload: &[u8]) {
    if cfg!(debug_assertions) {
        let any = ipc_schemas::Expect {
            source: None,
            model_id: None,
        };
        let limits = ipc_schemas::Limits::default();
        let bytes = bytemuck::bytes_of(h);
        if let Err(e) =
            ipc_schemas::validate::validate_raw(H::SIGNAL, bytes, payload, &limits, &any)
        {
            panic!(
                "vigil is about to publish an invalid {} frame ({}): {e}",
                H::SIGNAL.as_str(),
                e.kind()
            );
        }
    }
}

/// `header` with `Common::payload_len` set to the bytes actually sent.
fn stamped<H: SignalHeader>(header: &H, len: usize) -> H {
    let mut h = *header;
    h.common_mut().payload_len = len as u64;
    h
}

/// A received sample, borrowed in place from shared memory.
pub struct Received<H: SignalHeader> {
    sample: Sample<ipc::Service, [PayloadBlock], H>,
}

impl<H: SignalHeader> Received<H> {
    pub fn header(&self) -> &H {
        self.sample.user_header()
    }

    /// The payload's `payload_len` bytes, or every byte of the slice when the header's length
    /// disagrees with the slice (validation then rejects the frame).
    pub fn payload(&self) -> &[u8] {
        payload_bytes(self.sample.payload(), self.header().common().payload_len)
    }

    /// The id of the publisher that sent the sample (iceoryx2's, not a header field the
    /// publisher writes), for [`crate::ipc::trust`].
    pub fn origin(&self) -> u128 {
        self.sample.origin().value()
    }
}

/// The timeout to hand iceoryx2's `Listener::timed_wait` for a wait of `d`: `d` rounded up
/// to whole microseconds (truncated, 999 ns would be the zero that blocks for ever), or None
/// (poll instead) for a zero wait.
pub fn listener_timeout(d: Duration) -> Option<Duration> {
    let micros = d.as_nanos().div_ceil(1_000);
    (micros >= 1).then(|| Duration::from_micros(u64::try_from(micros).unwrap_or(u64::MAX)))
}

/// A subscriber of one signal with the listener its publishers notify.
pub struct SignalSubscriber<H: SignalHeader> {
    name: String,
    subscriber: Subscriber<ipc::Service, [PayloadBlock], H>,
    listener: Listener<ipc::Service>,
    _pubsub: PubSubFactory<H>,
    _event: service::EventFactory,
}

/// What a listener reported since the last drain.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Wakeups {
    /// "Sample sent" notifications.
    pub sent: u64,
    /// Publishers whose process died.
    pub dead: u64,
    /// Notifiers created (a publisher appeared: connect to it).
    pub created: u64,
    /// Other events (notifier dropped).
    pub other: u64,
}

impl Wakeups {
    fn count(&mut self, id: EventId, n: u64) {
        match id.as_value() {
            service::EVENT_SENT => self.sent += n,
            service::EVENT_NOTIFIER_DEAD => self.dead += n,
            service::EVENT_NOTIFIER_CREATED => self.created += n,
            _ => self.other += n,
        }
    }

    /// Adds another drain's counts.
    pub fn add(&mut self, other: Wakeups) {
        self.sent += other.sent;
        self.dead += other.dead;
        self.created += other.created;
        self.other += other.other;
    }
}

/// A listener of `event`, retried a few times when iceoryx2 could not create its resource: a
/// node created meanwhile by another process cleans up dead nodes' resources, and a recorder
/// started among a dozen processes saw one such transient failure in a suite run (and exited).
fn create_listener(
    event: &service::EventFactory,
) -> Result<Listener<ipc::Service>, iceoryx2::port::listener::ListenerCreateError> {
    use iceoryx2::port::listener::ListenerCreateError;
    let mut tries = 0;
    loop {
        match event.listener_builder().create() {
            Err(ListenerCreateError::ResourceCreationFailed) if tries < 4 => {
                tries += 1;
                std::thread::sleep(std::time::Duration::from_millis(10 << tries));
            }
            result => return result,
        }
    }
}

impl<H: SignalHeader> SignalSubscriber<H> {
    /// Opens the signal's services and subscribes; the port is named `port_name` (its role, so
    /// publishers can wait for it).
    pub fn open_named(
        node: &Node<ipc::Service>,
        name: &str,
        port_name: &str,
    ) -> Result<Self, PortError> {
        let pubsub = service::open_pubsub::<H>(node, name)?;
        let event = service::open_event(node, name, H::SIGNAL)?;
        let port = PortName::new(port_name).map_err(|source| PortError::PortName {
            name: port_name.to_string(),
            source,
        })?;
        let subscriber = pubsub
            .subscriber_builder()
            .name(&port)
            .create()
            .map_err(|source| PortError::Subscriber {
                name: name.to_string(),
                source,
            })?;
        let listener = create_listener(&event).map_err(|source| PortError::Listener {
            name: name.to_string(),
            source,
        })?;
        Ok(SignalSubscriber {
            name: name.to_string(),
            subscriber,
            listener,
            _pubsub: pubsub,
            _event: event,
        })
    }

    /// [`SignalSubscriber::open_named`] with the port named `vigil`.
    pub fn open(node: &Node<ipc::Service>, name: &str) -> Result<Self, PortError> {
        Self::open_named(node, name, "vigil")
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The listener to attach to a `WaitSet`.
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// Consumes the listener's pending events without blocking (a `WaitSet` callback must, or
    /// the next wait returns at once).
    pub fn drain_events(&self) -> Wakeups {
        let mut w = Wakeups::default();
        let _ = self.listener.try_wait(|a| w.count(a.id, a.count));
        w
    }

    /// Blocks up to `timeout` for events, then drains them; returns for every value.
    /// iceoryx2's timed wait truncates its timeout to whole microseconds and blocks for ever on
    /// zero (../shared/PLATFORM-NOTES.md), so a zero timeout only polls and any other is
    /// rounded up to the next whole microsecond.
    pub fn wait(&self, timeout: Duration) -> Wakeups {
        let mut w = Wakeups::default();
        let _ = match listener_timeout(timeout) {
            Some(t) => self.listener.timed_wait(|a| w.count(a.id, a.count), t),
            None => self.listener.try_wait(|a| w.count(a.id, a.count)),
        };
        w
    }

    /// Connects to publishers that appeared since the last call. `receive` does this too; call it
    /// on a notifier-created event so a short-lived publisher's samples are not missed.
    pub fn update_connections(&self) -> Result<(), ReceiveError> {
        self.subscriber
            .update_connections()
            .map_err(|source| ReceiveError::Connect {
                name: self.name.clone(),
                source,
            })
    }

    /// Whether a sample is waiting, without taking it.
    pub fn has_samples(&self) -> Result<bool, ReceiveError> {
        self.subscriber
            .has_samples()
            .map_err(|source| ReceiveError::Connect {
                name: self.name.clone(),
                source,
            })
    }

    /// Calls `f(publisher id, its node's id)` for each publisher of the service.
    pub fn publishers(&self, f: &mut dyn FnMut(u128, &iceoryx2::identifiers::UniqueNodeId)) {
        use iceoryx2::service::port_factory::PortFactory;
        self._pubsub.dynamic_config().list_publishers(|p| {
            f(p.publisher_id.value(), &p.node_id);
            CallbackProgression::Continue
        });
    }

    /// The next received sample, if any. The sample borrows shared memory in place.
    pub fn receive(&self) -> Result<Option<Received<H>>, ReceiveError> {
        let sample = self
            .subscriber
            .receive()
            .map_err(|source| ReceiveError::Receive {
                name: self.name.clone(),
                source,
            })?;
        Ok(sample.map(|sample| Received { sample }))
    }
}
