//! Watching every service of a robot: the subscriber loop `vigil inspect` and `vigil record`
//! share.
//!
//! [`Watch::expect`] subscribes to named services before any publisher exists (creating them
//! with the contract's QoS), so a publisher that starts later connects to the subscriber at
//! its first send and nothing at the start of a run is lost. [`Watch::discover`] subscribes to
//! services that appeared (found by [`discover`]; services with a foreign header type are
//! skipped): the first call lists them itself, later ones take what a listing thread found —
//! listing every service of the machine takes milliseconds, at times tens of them (61 ms was
//! seen), which in the receiving thread let subscriber buffers overflow at a few hundred
//! frames per second. [`Watch::round`] sleeps on one WaitSet over all their listeners for
//! the round's length and hands every received frame, in place, to a callback. Each wake-up
//! drains at most [`DRAIN_MAX`] samples per service so a slow consumer cannot spin; every round
//! also drains all services once, which is how history samples (`context`, `episode`) arrive —
//! they come without a notification. SIGINT and SIGTERM end the round and are reported; the
//! caller then calls [`Watch::drain_all`] so frames received before the signal are not lost.
//! Receive errors are counted and logged, never dropped silently.

use core::cell::Cell;
use core::time::Duration;
use std::sync::mpsc::{sync_channel, Receiver, TryRecvError};
use std::time::Instant;

use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use ipc_schemas::service::parse_service_name;
use ipc_schemas::Signal;

use super::discover::{discover, discover_counted, service_files, DiscoverError, ServiceInfo};
use super::ports::{PortError, ReceiveError};
use super::shutdown;
use super::tap::{open_subscriber, AnySubscriber};
use crate::diag::Level;

/// Most samples taken from one service per wake-up; the rest wait for the next one. At least
/// a subscriber's whole buffer, so one drain empties a service that is not being refilled.
pub const DRAIN_MAX: usize = Signal::MAX_SUBSCRIBER_BUFFER;

/// How often the listing thread looks for new services.
pub const DISCOVER_EVERY: Duration = Duration::from_millis(200);

/// Longest time between two full listings while iceoryx2's service directory holds the same
/// files (the services' node counts are refreshed then).
pub const FULL_LISTING_EVERY: Duration = Duration::from_secs(5);

/// Why watching failed.
#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    #[error(transparent)]
    Discover(#[from] DiscoverError),
    #[error("cannot create a WaitSet")]
    WaitSetCreate(#[from] iceoryx2::waitset::WaitSetCreateError),
    #[error("cannot attach {service:?} to the WaitSet")]
    Attach {
        service: String,
        #[source]
        source: iceoryx2::waitset::WaitSetAttachmentError,
    },
    #[error("waiting on the WaitSet failed")]
    Wait(#[from] iceoryx2::waitset::WaitSetRunError),
    #[error("{0:?} is not a contract service name")]
    NotAContractName(String),
    #[error(transparent)]
    Port(#[from] PortError),
}

/// What a round hands each frame to: `(index, service, header bytes, payload)`.
pub type OnFrame<'f> = dyn FnMut(usize, &ServiceInfo, &[u8], &[u8]) + 'f;

/// How a round ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RoundEnd {
    Elapsed,
    /// SIGINT or SIGTERM arrived.
    Terminate,
}

/// The services being watched, by index (stable for the life of the watch).
pub struct Watch<'n> {
    node: &'n Node<ipc::Service>,
    config: Config,
    prefix: String,
    robot: Option<String>,
    port_name: String,
    pub infos: Vec<ServiceInfo>,
    subs: Vec<Box<dyn AnySubscriber>>,
    pub skipped: Vec<ServiceInfo>,
    /// Receive calls that failed (the frames they would have returned are lost); a `Cell`
    /// because the WaitSet's guards borrow the subscribers while errors are counted.
    receive_errors: Cell<u64>,
    /// The listing thread's findings, once it runs (it ends when this is dropped).
    listings: Option<Receiver<Result<Vec<ServiceInfo>, DiscoverError>>>,
    /// Full listings made so far (by this thread or the listing thread).
    full_listings: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl<'n> Watch<'n> {
    /// A watch of the services under `prefix` (and `robot`, if given) whose subscriber ports are
    /// named `port_name` (the watcher's role, e.g. `vigil-record`).
    pub fn new(
        node: &'n Node<ipc::Service>,
        config: Config,
        prefix: &str,
        robot: Option<&str>,
        port_name: &str,
    ) -> Self {
        Watch {
            node,
            config,
            prefix: prefix.to_string(),
            robot: robot.map(str::to_string),
            port_name: port_name.to_string(),
            infos: Vec::new(),
            subs: Vec::new(),
            skipped: Vec::new(),
            receive_errors: Cell::new(0),
            listings: None,
            full_listings: Default::default(),
        }
    }

    /// Full listings of the services made so far: one at the first [`Watch::discover`], then
    /// one whenever iceoryx2's service directory changed, and at least every
    /// [`FULL_LISTING_EVERY`].
    pub fn full_listings(&self) -> u64 {
        self.full_listings
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    /// Receive calls that failed so far (each lost what it would have returned).
    pub fn receive_errors(&self) -> u64 {
        self.receive_errors.get()
    }

    fn known(&self, name: &str) -> bool {
        self.infos
            .iter()
            .chain(&self.skipped)
            .any(|i| i.name == name)
    }

    /// Subscribes to the services named in `names` now, creating those that do not exist yet;
    /// returns the indices added (names already watched are skipped).
    pub fn expect(&mut self, names: &[String]) -> Result<std::ops::Range<usize>, WatchError> {
        let first = self.infos.len();
        for name in names {
            if self.known(name) {
                continue;
            }
            let parts = parse_service_name(name)
                .ok_or_else(|| WatchError::NotAContractName(name.clone()))?;
            let sub = open_subscriber(self.node, parts.signal, name, &self.port_name)?;
            self.subs.push(sub);
            self.infos.push(ServiceInfo {
                name: name.clone(),
                robot: parts.robot.to_string(),
                signal: parts.signal,
                source: parts.source,
                layer: parts.layer,
                header_type: parts.signal.header_type_name().to_string(),
                compatible: true,
                nodes: 0,
            });
        }
        Ok(first..self.infos.len())
    }

    /// Subscribes to services that appeared; returns the indices added. The first call lists
    /// the services itself and starts the listing thread; later calls only take its latest
    /// listing, never waiting for one.
    pub fn discover(&mut self) -> Result<std::ops::Range<usize>, WatchError> {
        let listing = match &self.listings {
            None => {
                self.full_listings
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let now = discover(&self.config, &self.prefix, self.robot.as_deref())?;
                self.listings = Some(self.start_listing());
                now
            }
            Some(rx) => {
                let mut latest = None;
                loop {
                    match rx.try_recv() {
                        Ok(l) => latest = Some(l),
                        Err(TryRecvError::Empty) => break,
                        // The thread ended (it cannot list): list here, as before it ran.
                        Err(TryRecvError::Disconnected) => {
                            self.full_listings
                                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            latest =
                                Some(discover(&self.config, &self.prefix, self.robot.as_deref()));
                            break;
                        }
                    }
                }
                match latest {
                    Some(l) => l?,
                    None => return Ok(self.infos.len()..self.infos.len()),
                }
            }
        };
        self.subscribe(listing)
    }

    /// A thread that looks every [`DISCOVER_EVERY`] whether iceoryx2's service directory
    /// changed, and lists the services when it did (and at least every
    /// [`FULL_LISTING_EVERY`]), until the watch is dropped or termination is requested.
    fn start_listing(&self) -> Receiver<Result<Vec<ServiceInfo>, DiscoverError>> {
        let (tx, rx) = sync_channel(1);
        let (config, prefix, robot) =
            (self.config.clone(), self.prefix.clone(), self.robot.clone());
        let full = self.full_listings.clone();
        let spawned = std::thread::Builder::new()
            .name("vigil-discover".into())
            .spawn(move || {
                // The files of the last complete listing the receiving loop has, and when it
                // was made (none yet: the loop's own first listing may predate a service).
                let mut settled: Option<(Vec<std::ffi::OsString>, Instant)> = None;
                while shutdown::sleep(DISCOVER_EVERY).is_ok() {
                    let files = service_files(&config);
                    if let (Some(f), Some((last, at))) = (&files, &settled) {
                        if f == last && at.elapsed() < FULL_LISTING_EVERY {
                            continue;
                        }
                    }
                    full.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let listing = discover_counted(&config, &prefix, robot.as_deref());
                    // A service whose file exists but that the listing did not see was still
                    // being created: list again next time.
                    settled = match (&listing, files) {
                        (Ok((_, seen)), Some(f)) if *seen >= f.len() => Some((f, Instant::now())),
                        _ => None,
                    };
                    match tx.try_send(listing.map(|(found, _)| found)) {
                        Ok(()) => {}
                        // The last one not taken yet: this one is lost, so list again next time.
                        Err(std::sync::mpsc::TrySendError::Full(_)) => settled = None,
                        Err(std::sync::mpsc::TrySendError::Disconnected(_)) => break,
                    }
                }
            });
        if let Err(e) = spawned {
            crate::diag!(
                Level::Warn,
                "watch",
                "cannot start the listing thread ({e}): services are listed in the receiving loop"
            );
        }
        rx
    }

    fn subscribe(
        &mut self,
        listing: Vec<ServiceInfo>,
    ) -> Result<std::ops::Range<usize>, WatchError> {
        let first = self.infos.len();
        for info in listing {
            if self.known(&info.name) {
                continue;
            }
            if !info.compatible {
                self.skipped.push(info);
                continue;
            }
            match open_subscriber(self.node, info.signal, &info.name, &self.port_name) {
                Ok(s) => {
                    self.subs.push(s);
                    self.infos.push(info);
                }
                Err(e) => {
                    crate::diag!(Level::Warn, "watch", "skipping {}: {e}", info.name);
                    self.skipped.push(info);
                }
            }
        }
        Ok(first..self.infos.len())
    }

    /// Takes up to [`DRAIN_MAX`] pending frames of subscriber `i`, counting a receive error.
    fn drain_one(&self, i: usize, f: &mut OnFrame<'_>) {
        let (Some(s), Some(info)) = (self.subs.get(i), self.infos.get(i)) else {
            return;
        };
        if let Err(e) = s.drain(DRAIN_MAX, &mut |h, p| f(i, info, h, p)) {
            self.receive_failed(&e);
        }
    }

    fn receive_failed(&self, e: &ReceiveError) {
        let n = self.receive_errors.get() + 1;
        self.receive_errors.set(n);
        if n <= 10 || n.is_power_of_two() {
            crate::diag!(Level::Warn, "watch", "{e} ({n} receive errors so far)");
        }
    }

    /// Drains every service once (after a termination request, before finishing).
    pub fn drain_all(&self, f: &mut OnFrame<'_>) {
        for i in 0..self.subs.len() {
            if let Some(s) = self.subs.get(i) {
                s.drain_events();
            }
            self.drain_one(i, f);
        }
    }

    /// Watches for `round`, calling `f(index, info, header, payload)` for every frame.
    pub fn round(&mut self, round: Duration, f: &mut OnFrame<'_>) -> Result<RoundEnd, WatchError> {
        if self.subs.is_empty() {
            return Ok(match shutdown::sleep(round) {
                Ok(()) => RoundEnd::Elapsed,
                Err(_) => RoundEnd::Terminate,
            });
        }
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()?;
        let _wake = shutdown::attach(&waitset).map_err(|source| WatchError::Attach {
            service: "shutdown".to_string(),
            source,
        })?;
        let mut guards = Vec::with_capacity(self.subs.len());
        for s in &self.subs {
            guards.push(
                waitset
                    .attach_notification(s.listener())
                    .map_err(|source| WatchError::Attach {
                        service: s.service().to_string(),
                        source,
                    })?,
            );
        }
        for i in 0..self.subs.len() {
            self.drain_one(i, f);
        }
        let start = Instant::now();
        while let Some(remaining) = round.checked_sub(start.elapsed()) {
            if shutdown::requested() {
                return Ok(RoundEnd::Terminate);
            }
            let result = waitset.wait_and_process_once_with_timeout(
                |id| {
                    for (i, ((s, g), info)) in
                        self.subs.iter().zip(&guards).zip(&self.infos).enumerate()
                    {
                        if id.has_event_from(g) {
                            s.drain_events();
                            if let Err(e) = s.update_connections() {
                                self.receive_failed(&e);
                            }
                            if let Err(e) = s.drain(DRAIN_MAX, &mut |h, p| f(i, info, h, p)) {
                                self.receive_failed(&e);
                            }
                        }
                    }
                    CallbackProgression::Continue
                },
                remaining,
            );
            // An interrupt is any signal (SIGCONT too): only the latch says to stop.
            if result? == WaitSetRunResult::TerminationRequest || shutdown::requested() {
                return Ok(RoundEnd::Terminate);
            }
        }
        Ok(if shutdown::requested() {
            RoundEnd::Terminate
        } else {
            RoundEnd::Elapsed
        })
    }
}
