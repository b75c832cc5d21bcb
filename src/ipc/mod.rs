//! iceoryx2 plumbing for vigil's processes.
//!
//! Data flows through these layers: [`env`] says where iceoryx2 keeps its files and creates a
//! process's node; [`ports`] opens one signal's typed publisher (loan, write in place, send,
//! notify) or subscriber (sleep on the listener, borrow the sample in place); [`tap`] erases
//! the header type for tools that handle every signal alike; [`trust`] says which publishers a
//! subscriber accepts; [`discover`] lists the contract's
//! services and nodes; [`station`] is the event loop of the processes that judge frames
//! (sidecar, router); [`watch`] is the subscriber loop over every service of a robot that
//! `vigil inspect` and `vigil record` share; [`shutdown`] ends every process's loop on SIGINT
//! or SIGTERM, whatever it waits on. Ports are opened with the contract's QoS
//! (`ipc_schemas::service`).

pub mod discover;
pub mod env;
pub mod ports;
pub mod shutdown;
pub mod station;
pub mod tap;
pub mod trust;
pub mod watch;

pub use env::{create_node, ConfigError, IpcEnv, NodeError, NodeHandle};
pub use ports::{
    PortError, ReceiveError, Received, SendError, SignalPublisher, SignalSubscriber, WaitError,
    Wakeups,
};
