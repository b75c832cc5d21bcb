//! Watching every service of a robot: the subscriber loop `vigil inspect` and `vigil record`
//! share.
//!
//! [`Watch::round`] first subscribes to services that appeared since the last round (found by
//! [`crate::inspect::discover`]; services with a foreign header type are skipped), then sleeps
//! on one WaitSet over all their listeners for the round's length and hands every received
//! frame, in place, to a callback. Each wake-up drains at most [`DRAIN_MAX`] samples per
//! service so a slow consumer cannot spin; every round also drains all services once, which is
//! how history samples (`context`, `episode`) arrive — they come without a notification.
//! SIGINT and SIGTERM end the round and are reported.

use core::time::Duration;
use std::time::Instant;

use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;

use crate::inspect::{discover, DiscoverError, ServiceInfo};
use crate::tap::{open_subscriber, AnySubscriber};

/// Most samples taken from one service per wake-up; the rest wait for the next one.
pub const DRAIN_MAX: usize = 16;

/// Why watching failed.
#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    #[error(transparent)]
    Discover(#[from] DiscoverError),
    #[error("WaitSet: {0}")]
    WaitSet(String),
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
    pub infos: Vec<ServiceInfo>,
    subs: Vec<Box<dyn AnySubscriber>>,
    pub skipped: Vec<ServiceInfo>,
}

impl<'n> Watch<'n> {
    pub fn new(
        node: &'n Node<ipc::Service>,
        config: Config,
        prefix: &str,
        robot: Option<&str>,
    ) -> Self {
        Watch {
            node,
            config,
            prefix: prefix.to_string(),
            robot: robot.map(str::to_string),
            infos: Vec::new(),
            subs: Vec::new(),
            skipped: Vec::new(),
        }
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    /// Subscribes to services that appeared; returns the indices added.
    pub fn discover(&mut self) -> Result<std::ops::Range<usize>, WatchError> {
        let first = self.infos.len();
        for info in discover(&self.config, &self.prefix, self.robot.as_deref())? {
            if self
                .infos
                .iter()
                .chain(&self.skipped)
                .any(|i| i.name == info.name)
            {
                continue;
            }
            if !info.compatible {
                self.skipped.push(info);
                continue;
            }
            match open_subscriber(self.node, info.signal, &info.name) {
                Ok(s) => {
                    self.subs.push(s);
                    self.infos.push(info);
                }
                Err(e) => {
                    crate::log!(
                        crate::logging::Level::Warn,
                        "watch",
                        "skipping {}: {e}",
                        info.name
                    );
                    self.skipped.push(info);
                }
            }
        }
        Ok(first..self.infos.len())
    }

    /// Watches for `round`, calling `f(index, info, header, payload)` for every frame.
    pub fn round(&mut self, round: Duration, f: &mut OnFrame<'_>) -> Result<RoundEnd, WatchError> {
        if self.subs.is_empty() {
            return Ok(match self.node.wait(round) {
                Ok(()) => RoundEnd::Elapsed,
                Err(_) => RoundEnd::Terminate,
            });
        }
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
            .map_err(|e| WatchError::WaitSet(format!("cannot create: {e:?}")))?;
        let mut guards = Vec::with_capacity(self.subs.len());
        for s in &self.subs {
            guards.push(waitset.attach_notification(s.listener()).map_err(|e| {
                WatchError::WaitSet(format!("cannot attach {}: {e:?}", s.service()))
            })?);
        }
        for (i, (s, info)) in self.subs.iter().zip(&self.infos).enumerate() {
            let _ = s.drain(DRAIN_MAX, &mut |h, p| f(i, info, h, p));
        }
        let start = Instant::now();
        while let Some(remaining) = round.checked_sub(start.elapsed()) {
            let result = waitset.wait_and_process_once_with_timeout(
                |id| {
                    for (i, ((s, g), info)) in
                        self.subs.iter().zip(&guards).zip(&self.infos).enumerate()
                    {
                        if id.has_event_from(g) {
                            s.drain_events();
                            let _ = s.update_connections();
                            let _ = s.drain(DRAIN_MAX, &mut |h, p| f(i, info, h, p));
                        }
                    }
                    CallbackProgression::Continue
                },
                remaining,
            );
            match result {
                Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => {
                    return Ok(RoundEnd::Terminate)
                }
                Ok(_) => {}
                Err(e) => return Err(WatchError::WaitSet(format!("{e:?}"))),
            }
        }
        Ok(RoundEnd::Elapsed)
    }
}
