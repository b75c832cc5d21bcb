//! iceoryx2 plumbing for vigil's processes: nodes, typed publishers and subscribers.
//!
//! [`IpcEnv`] says where iceoryx2 keeps its files (so tests and several vigil deployments are
//! isolated from each other and from a user's other iceoryx2 applications); [`create_node`]
//! builds a node that handles SIGINT/SIGTERM as termination requests and removes the stale
//! resources of dead nodes at start-up. A [`SignalPublisher`] pairs a publisher with the
//! signal's notifier and notifies after every send; a [`SignalSubscriber`] pairs a subscriber
//! with a listener, so a process sleeps in a `WaitSet` until data arrives. Ports are opened
//! with the contract's QoS (`ipc_schemas::service`).

use core::time::Duration;

use iceoryx2::port::event_id::EventId;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use ipc_schemas::service::{self, PubSubFactory};
use ipc_schemas::SignalHeader;

/// Environment variable: iceoryx2 file-name prefix for every file vigil creates.
pub const ENV_PREFIX: &str = "VIGIL_IOX2_PREFIX";
/// Environment variable: iceoryx2 root directory for node and service files.
pub const ENV_ROOT: &str = "VIGIL_IOX2_ROOT";
/// Environment variable: an iceoryx2 TOML config file to start from.
pub const ENV_CONFIG: &str = "VIGIL_IOX2_CONFIG";

/// Where iceoryx2 keeps its files.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct IpcEnv {
    /// iceoryx2 config file to start from; iceoryx2's defaults when `None`.
    pub config_file: Option<String>,
    /// File-name prefix (`[global] prefix`); iceoryx2's `iox2_` when `None`.
    pub prefix: Option<String>,
    /// Root path (`[global] root-path`); iceoryx2's `/tmp/iceoryx2/` when `None`.
    pub root: Option<String>,
}

/// Errors setting up iceoryx2.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("invalid iceoryx2 setting {what} = {value:?}: {reason}")]
    Setting {
        what: &'static str,
        value: String,
        reason: String,
    },
    #[error("cannot create the iceoryx2 node {name:?}: {reason}")]
    Node { name: String, reason: String },
    #[error(transparent)]
    Open(#[from] service::OpenError),
    #[error("cannot create a publisher on {name:?}: {reason}")]
    Publisher { name: String, reason: String },
    #[error("cannot create a subscriber on {name:?}: {reason}")]
    Subscriber { name: String, reason: String },
    #[error("cannot create an event port on {name:?}: {reason}")]
    EventPort { name: String, reason: String },
}

/// Errors sending a frame.
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    #[error("payload of {len} bytes exceeds the publisher's {max} bytes")]
    TooLarge { len: usize, max: usize },
    #[error("cannot loan a sample on {name:?}: {reason}")]
    Loan { name: String, reason: String },
    #[error("cannot send on {name:?}: {reason}")]
    Send { name: String, reason: String },
    #[error("sent on {name:?} but cannot notify: {reason}")]
    Notify { name: String, reason: String },
}

/// Errors receiving a frame.
#[derive(Debug, thiserror::Error)]
#[error("cannot receive on {name:?}: {reason}")]
pub struct ReceiveError {
    pub name: String,
    pub reason: String,
}

impl IpcEnv {
    /// Reads [`ENV_CONFIG`], [`ENV_PREFIX`] and [`ENV_ROOT`].
    pub fn from_env() -> Self {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        IpcEnv {
            config_file: var(ENV_CONFIG),
            prefix: var(ENV_PREFIX),
            root: var(ENV_ROOT),
        }
    }

    /// The iceoryx2 configuration these settings describe.
    pub fn config(&self) -> Result<Config, IpcError> {
        let setting = |what, value: &str, reason: String| IpcError::Setting {
            what,
            value: value.to_string(),
            reason,
        };
        let mut config = match &self.config_file {
            Some(path) => {
                let file = FilePath::new(path.as_bytes())
                    .map_err(|e| setting("config file", path, format!("{e:?}")))?;
                Config::from_file(&file)
                    .map_err(|e| setting("config file", path, format!("{e:?}")))?
            }
            None => Config::default(),
        };
        if let Some(prefix) = &self.prefix {
            config.global.prefix = FileName::new(prefix.as_bytes())
                .map_err(|e| setting("prefix", prefix, format!("{e:?}")))?;
        }
        if let Some(root) = &self.root {
            let mut dir = root.clone();
            if !dir.ends_with('/') {
                dir.push('/');
            }
            let path =
                Path::new(dir.as_bytes()).map_err(|e| setting("root", root, format!("{e:?}")))?;
            config.global.set_root_path(&path);
        }
        // vigil removes dead nodes itself right after creating its node, so it can report
        // what it removed (iceoryx2's own clean-up at creation is silent).
        config.global.node.cleanup_dead_nodes_on_creation = false;
        Ok(config)
    }
}

/// A node and what its start-up cleaned.
pub struct NodeHandle {
    pub node: Node<ipc::Service>,
    /// Dead nodes whose stale resources were removed at start-up.
    pub cleaned_dead_nodes: u64,
    /// Dead nodes that could not be cleaned (e.g. another user's).
    pub failed_cleanups: u64,
}

/// Creates a node named `name` that turns SIGINT/SIGTERM into termination requests, and
/// removes stale resources of dead nodes.
pub fn create_node(name: &str, env: &IpcEnv) -> Result<NodeHandle, IpcError> {
    let config = env.config()?;
    let err = |reason: String| IpcError::Node {
        name: name.to_string(),
        reason,
    };
    let node_name = NodeName::new(name).map_err(|e| err(format!("{e:?}")))?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(|e| err(format!("{e:?}")))?;
    let state = node.try_cleanup_dead_nodes();
    Ok(NodeHandle {
        node,
        cleaned_dead_nodes: state.cleanups,
        failed_cleanups: state.failed_cleanups,
    })
}

/// A publisher of one signal that notifies the signal's listeners after every send.
pub struct SignalPublisher<H: SignalHeader> {
    name: String,
    max_payload: usize,
    publisher: Publisher<ipc::Service, [u8], H>,
    notifier: Notifier<ipc::Service>,
    // Keep the factories alive as long as the ports.
    _pubsub: PubSubFactory<H>,
    _event: service::EventFactory,
}

impl<H: SignalHeader> SignalPublisher<H> {
    /// Opens the signal's services and creates a publisher with a static slice of
    /// `max_payload` bytes. Fails if the signal already has its maximum of publishers.
    pub fn open(
        node: &Node<ipc::Service>,
        name: &str,
        max_payload: usize,
    ) -> Result<Self, IpcError> {
        let pubsub = service::open_pubsub::<H>(node, name)?;
        let event = service::open_event(node, name, H::SIGNAL)?;
        let publisher = service::publisher_builder(&pubsub, max_payload)
            .create()
            .map_err(|e| IpcError::Publisher {
                name: name.to_string(),
                reason: format!("{e:?}"),
            })?;
        let notifier = event
            .notifier_builder()
            .default_event_id(EventId::new(service::EVENT_SENT))
            .create()
            .map_err(|e| IpcError::EventPort {
                name: name.to_string(),
                reason: format!("{e:?}"),
            })?;
        Ok(SignalPublisher {
            name: name.to_string(),
            max_payload: max_payload.max(1),
            publisher,
            notifier,
            _pubsub: pubsub,
            _event: event,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Connects to subscribers that appeared since the last send, delivering the kept history
    /// (`context`, `episode`) to late joiners. iceoryx2 does this only on send, so a
    /// publisher of a latched signal that sends rarely calls it periodically.
    pub fn update_connections(&self) -> Result<(), SendError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.publisher
            .update_connections()
            .map_err(|e| SendError::Send {
                name: self.name.clone(),
                reason: format!("{e:?}"),
            })
    }

    /// Sends `header` with a payload of `len` bytes that `fill` writes in place (the loaned
    /// memory is zeroed first), then notifies. Returns the number of subscribers reached.
    pub fn send_with(
        &self,
        header: &H,
        len: usize,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<usize, SendError> {
        if len > self.max_payload {
            return Err(SendError::TooLarge {
                len,
                max: self.max_payload,
            });
        }
        let mut sample = self
            .publisher
            .loan_slice(len)
            .map_err(|e| SendError::Loan {
                name: self.name.clone(),
                reason: format!("{e:?}"),
            })?;
        *sample.user_header_mut() = *header;
        fill(sample.payload_mut());
        self.finish(sample.send())
    }

    /// Sends `header` with a copy of `payload`, then notifies.
    pub fn send(&self, header: &H, payload: &[u8]) -> Result<usize, SendError> {
        if payload.len() > self.max_payload {
            return Err(SendError::TooLarge {
                len: payload.len(),
                max: self.max_payload,
            });
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(payload.len())
            .map_err(|e| SendError::Loan {
                name: self.name.clone(),
                reason: format!("{e:?}"),
            })?;
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(payload);
        self.finish(sample.send())
    }

    fn finish(&self, sent: Result<usize, iceoryx2::port::SendError>) -> Result<usize, SendError> {
        let reached = sent.map_err(|e| SendError::Send {
            name: self.name.clone(),
            reason: format!("{e:?}"),
        })?;
        self.notifier.notify().map_err(|e| SendError::Notify {
            name: self.name.clone(),
            reason: format!("{e:?}"),
        })?;
        Ok(reached)
    }
}

/// A subscriber of one signal with the listener its publishers notify.
pub struct SignalSubscriber<H: SignalHeader> {
    name: String,
    subscriber: Subscriber<ipc::Service, [u8], H>,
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
    /// Other events (notifier created or dropped).
    pub other: u64,
}

impl Wakeups {
    fn count(&mut self, id: EventId, n: u64) {
        match id.as_value() {
            service::EVENT_SENT => self.sent += n,
            service::EVENT_NOTIFIER_DEAD => self.dead += n,
            _ => self.other += n,
        }
    }

    /// Adds another drain's counts.
    pub fn add(&mut self, other: Wakeups) {
        self.sent += other.sent;
        self.dead += other.dead;
        self.other += other.other;
    }
}

impl<H: SignalHeader> SignalSubscriber<H> {
    pub fn open(node: &Node<ipc::Service>, name: &str) -> Result<Self, IpcError> {
        let pubsub = service::open_pubsub::<H>(node, name)?;
        let event = service::open_event(node, name, H::SIGNAL)?;
        let subscriber =
            pubsub
                .subscriber_builder()
                .create()
                .map_err(|e| IpcError::Subscriber {
                    name: name.to_string(),
                    reason: format!("{e:?}"),
                })?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| IpcError::EventPort {
                name: name.to_string(),
                reason: format!("{e:?}"),
            })?;
        Ok(SignalSubscriber {
            name: name.to_string(),
            subscriber,
            listener,
            _pubsub: pubsub,
            _event: event,
        })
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

    /// Blocks up to `timeout` for events, then drains them.
    pub fn wait(&self, timeout: Duration) -> Wakeups {
        let mut w = Wakeups::default();
        let _ = self
            .listener
            .timed_wait(|a| w.count(a.id, a.count), timeout);
        w
    }

    /// Connects to publishers that appeared since the last call. `receive` does this too; call it
    /// on a notifier-created event so a short-lived publisher's samples are not missed.
    pub fn update_connections(&self) -> Result<(), ReceiveError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.subscriber
            .update_connections()
            .map_err(|e| ReceiveError {
                name: self.name.clone(),
                reason: format!("{e:?}"),
            })
    }

    /// The next received sample, if any. The sample borrows shared memory in place.
    pub fn receive(&self) -> Result<Option<Sample<ipc::Service, [u8], H>>, ReceiveError> {
        self.subscriber.receive().map_err(|e| ReceiveError {
            name: self.name.clone(),
            reason: format!("{e:?}"),
        })
    }
}
