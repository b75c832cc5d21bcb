//! The event loop every vigil process that judges frames runs (`vigil sidecar`, `vigil
//! router`): its input services, the trust gate on each, a WaitSet over their listeners,
//! deadlines, dead publishers, housekeeping and the stats interval. The process itself is a
//! [`Handler`]: it is handed each admitted frame in place and asked when it next needs to be
//! woken; everything else here is the same for both.
//!
//! Data flow of one round: sleep on the WaitSet until a listener fires, the handler's next
//! deadline, the next stats interval or [`ROUND`] passes; drain the woken listeners' events
//! (quiet inputs' once per [`HOUSEKEEPING`]); then read the inputs. *Side* inputs (what frames
//! are judged with: robot state, context, episode, decisions; *quiet* ones are side inputs
//! that do not wake the loop, *awaited* ones wake it only while the handler waits for one) are
//! drained before every turn, and *stream* inputs one frame each in turn, so the parts of one
//! step are filed together and what was published before a frame is there when it is judged.
//! Reading is bounded ([`DRAIN_MAX`] turns) so a publisher faster than the process cannot keep
//! it reading. Then [`Handler::publisher_gone`] for each
//! publisher that died or left (after the state read meanwhile), [`Handler::after_round`]
//! (deadlines, logging), dead-node reaping once per [`HOUSEKEEPING`], and
//! [`Handler::interval`] once per stats period.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use ipc_schemas::Signal;
use serde_json::json;

use super::discover::reap_dead_nodes;
use super::shutdown;
use super::tap::{open_subscriber, AnySubscriber};
use super::trust::{Gate, PublisherInfo, Trust, TrustRule, Untrusted};
use super::watch::DRAIN_MAX;
use super::{PortError, ReceiveError};
use crate::clock::monotonic_ns;
use crate::diag::Level;

/// Longest sleep between rounds: latched `context` and `episode` arrive without a
/// notification, and the dead-node check runs between rounds.
pub const ROUND: Duration = Duration::from_millis(50);

/// How often dead nodes are looked for (at most), and the stats interval when there is none.
pub const HOUSEKEEPING: Duration = Duration::from_secs(1);

/// How an input is read in a round.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Order {
    /// Drained before every turn: what the stream's frames are judged with.
    Side,
    /// Read as [`Order::Side`], but its arrival does not wake the loop: what it carries only
    /// matters when a stream frame is judged and nothing waits for it (the router's robot
    /// state, context and truth, the sidecar's decisions; not the sidecar's robot state and
    /// context, which a complete attempt may wait for). Its listener stays out of the WaitSet;
    /// its events (a dead publisher) are looked at once per [`HOUSEKEEPING`]. iceoryx2 sends
    /// one datagram per listener until the listener drains it, so the socket never fills, and
    /// until then the publisher's notify sends nothing. A robot state at 500 Hz no longer
    /// wakes a process whose steps come at 10 Hz.
    Quiet,
    /// Read as [`Order::Quiet`], and it wakes the loop only while [`Handler::awaiting`] says
    /// a frame waits for it: the sidecar's robot state, which an attempt may wait for (the
    /// sample that passes its capture time) but which a controller sends at 100–1000 Hz, far
    /// more often than anything waits for it.
    Awaited,
    /// One frame per turn, in turn with the other streams.
    Stream,
}

/// One input service to open.
#[derive(Clone, Debug)]
pub struct InputSpec {
    pub signal: Signal,
    pub service: String,
    pub order: Order,
}

/// What a process does with its inputs.
pub trait Handler {
    /// A frame of input `k` from an admitted publisher, in place.
    fn frame(&mut self, k: usize, signal: Signal, header: &[u8], payload: &[u8]);
    /// A frame of input `k` from a publisher the trust rules refuse.
    fn refused(&mut self, k: usize);
    /// The publisher of input `k` died (`died`: iceoryx2 notifier-dead event) or left (its
    /// notifier was dropped).
    fn publisher_gone(&mut self, _k: usize, _died: bool) {}
    /// When the handler next needs a round, CLOCK_MONOTONIC ns.
    fn next_deadline_ns(&self) -> Option<u64>;
    /// Whether something waits for an [`Order::Awaited`] input: asked before every sleep.
    fn awaiting(&self) -> bool {
        false
    }
    /// After every round's reading: expire deadlines, log.
    fn after_round(&mut self);
    /// Once per stats period, and at the end: the interval from `start_ns` to `end_ns` ended;
    /// `receive_errors` failed receives so far.
    fn interval(&mut self, start_ns: u64, end_ns: u64, receive_errors: u64);
    /// At the end, after the last frames were handed over: publish what is still open.
    fn finish(&mut self);
    /// A JSON event for the process's stdout (publishers seen, refused, dead).
    fn event(&mut self, event: serde_json::Value);
}

/// How the loop runs.
#[derive(Clone, Copy, Debug)]
pub struct LoopOptions {
    /// Poll instead of sleeping on the WaitSet.
    pub spin: bool,
    /// The stats period (`HOUSEKEEPING` when `None`).
    pub stats_every: Option<Duration>,
    /// End after this long (`None`: until SIGINT/SIGTERM).
    pub duration: Option<Duration>,
}

/// Why the loop could not start or run.
#[derive(Debug, thiserror::Error)]
pub enum StationError {
    #[error(transparent)]
    Port(#[from] PortError),
    #[error("cannot build the WaitSet: {0}")]
    WaitSet(String),
}

/// How the loop ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LoopEnd {
    /// SIGINT or SIGTERM.
    Terminated,
    /// `duration` passed.
    Elapsed,
}

struct Input {
    signal: Signal,
    sub: Box<dyn AnySubscriber>,
    order: Order,
}

/// What an input saw (apart from the ports, which the WaitSet's guards borrow).
#[derive(Default)]
struct Seen {
    gate: Gate,
    /// Notifier-dead events seen.
    dead: u64,
    /// Times its listener woke the loop.
    wakes: u64,
}

/// A process's inputs and what they saw.
pub struct Station {
    inputs: Vec<Input>,
    reader: Reader,
}

/// Reads the inputs through the trust gate.
struct Reader {
    seen: Vec<Seen>,
    trust: Trust,
    config: Config,
    /// The process's name in logs.
    who: &'static str,
    refused: Vec<serde_json::Value>,
    receive_errors: u64,
    /// Inputs whose publisher went this round, and whether it died: told after the round's
    /// reading (capacity for every input, so the loop does not allocate).
    gone: Vec<(usize, bool)>,
    /// Sleeps a listener ended.
    woken: u64,
}

impl Station {
    /// Opens every input as a subscriber port named `port_name` (publishers can wait for it).
    pub fn open(
        node: &Node<ipc::Service>,
        specs: &[InputSpec],
        port_name: &str,
        (who, trust): (&'static str, Vec<TrustRule>),
    ) -> Result<Station, StationError> {
        let mut inputs = Vec::with_capacity(specs.len());
        for s in specs {
            inputs.push(Input {
                signal: s.signal,
                sub: open_subscriber(node, s.signal, &s.service, port_name)?,
                order: s.order,
            });
        }
        Ok(Station {
            reader: Reader {
                seen: specs.iter().map(|_| Seen::default()).collect(),
                trust: Trust::new(trust),
                config: node.config().clone(),
                who,
                refused: Vec::new(),
                receive_errors: 0,
                gone: Vec::with_capacity(specs.len()),
                woken: 0,
            },
            inputs,
        })
    }

    /// The services whose publisher died at least once.
    pub fn dead_publishers(&self) -> Vec<String> {
        self.inputs
            .iter()
            .zip(&self.reader.seen)
            .filter(|(_, s)| s.dead > 0)
            .map(|(i, _)| i.sub.service().to_string())
            .collect()
    }

    /// Publishers the trust rules refused, as logged.
    pub fn refused(&self) -> &[serde_json::Value] {
        &self.reader.refused
    }

    /// Receives that failed.
    pub fn receive_errors(&self) -> u64 {
        self.reader.receive_errors
    }

    /// Sleeps a listener ended: the loop's wake-ups by frames (not by a deadline or
    /// `ROUND`), each a few tens of µs of CPU on these VMs.
    pub fn wakes(&self) -> u64 {
        self.reader.woken
    }

    /// How many of those wake-ups each input's listener took part in, by service (a quiet
    /// input's never; an awaited one's only while something waited for it); one wake-up can
    /// count for several.
    pub fn input_wakes(&self) -> Vec<(String, u64)> {
        self.inputs
            .iter()
            .zip(&self.reader.seen)
            .map(|(i, s)| (i.sub.service().to_string(), s.wakes))
            .collect()
    }

    /// Runs rounds until a termination request or `opts.duration`.
    pub fn run(
        &mut self,
        h: &mut dyn Handler,
        opts: &LoopOptions,
    ) -> Result<LoopEnd, StationError> {
        let Station { inputs, reader } = self;
        let inputs = &inputs[..];
        // Two WaitSets over the same listeners when an input is awaited: `awaiting` watches
        // it too and is slept on while the handler waits for it; `idle` leaves it out, so its
        // frames do not wake the loop (its one pending datagram wakes `awaiting` at once when
        // the loop changes over, which only reads what it would read anyway).
        let idle = Watch::new(false)?;
        let awaiting = inputs
            .iter()
            .any(|i| i.order == Order::Awaited)
            .then(|| Watch::new(true))
            .transpose()?;
        let idle = idle.attach(inputs)?;
        let awaiting = awaiting.as_ref().map(|w| w.attach(inputs)).transpose()?;
        let started = Instant::now();
        let every = opts.stats_every.unwrap_or(HOUSEKEEPING);
        let (mut next_interval, mut interval_start) = (Instant::now() + every, monotonic_ns());
        let mut next_reap = Instant::now() + HOUSEKEEPING;
        let mut triggered = vec![false; inputs.len()];
        let mut look_at_quiet = true;
        let end = loop {
            let now = Instant::now();
            if opts.duration.is_some_and(|u| started.elapsed() >= u) {
                break LoopEnd::Elapsed;
            }
            let mut timeout = ROUND
                .min(next_interval.saturating_duration_since(now))
                .min(next_reap.saturating_duration_since(now));
            if let Some(d) = h.next_deadline_ns() {
                timeout = timeout.min(Duration::from_nanos(d.saturating_sub(monotonic_ns())));
            }
            if let Some(u) = opts.duration {
                timeout = timeout.min(u.saturating_sub(started.elapsed()));
            }
            for (t, i) in triggered.iter_mut().zip(inputs) {
                let quiet = matches!(i.order, Order::Quiet | Order::Awaited);
                *t = opts.spin || (quiet && look_at_quiet);
            }
            look_at_quiet = false;
            let mut terminated = false;
            if !opts.spin {
                let watch = match &awaiting {
                    Some(a) if h.awaiting() => a,
                    _ => &idle,
                };
                terminated = watch.wait(timeout, &mut triggered, reader)?;
            }
            reader.wakeups(inputs, &triggered);
            reader.read_round(inputs, h);
            reader.tell_gone(inputs, h);
            terminated |= shutdown::requested();
            h.after_round();
            if terminated {
                break LoopEnd::Terminated;
            }
            if Instant::now() >= next_reap {
                // Scheduled from now, not from the last deadline: a slow round never piles
                // them up.
                next_reap = Instant::now() + HOUSEKEEPING;
                let _ = reap_dead_nodes(&reader.config);
                look_at_quiet = true;
            }
            if Instant::now() >= next_interval {
                next_interval = Instant::now() + every;
                let end = monotonic_ns();
                h.interval(interval_start, end, reader.receive_errors);
                interval_start = end;
            }
        };
        // What arrived before the end is handed over, so it is judged with what it has.
        for k in 0..inputs.len() {
            reader.receive(inputs, k, h, DRAIN_MAX);
        }
        h.finish();
        let end_ns = monotonic_ns();
        h.interval(interval_start, end_ns, reader.receive_errors);
        Ok(end)
    }
}

/// One WaitSet; `awaited`: whether it also watches the awaited inputs.
struct Watch {
    waitset: WaitSet<ipc::Service>,
    awaited: bool,
}

/// A [`Watch`]'s attachments: `guards[g]` wakes the loop for input `woken[g]`.
struct Attached<'w, 'a> {
    waitset: &'w WaitSet<ipc::Service>,
    guards: Vec<WaitSetGuard<'w, 'a, ipc::Service>>,
    woken: Vec<usize>,
    _wake: Option<WaitSetGuard<'w, 'static, ipc::Service>>,
}

impl Watch {
    fn new(awaited: bool) -> Result<Watch, StationError> {
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
            .map_err(|e| StationError::WaitSet(format!("{e:?}")))?;
        Ok(Watch { waitset, awaited })
    }

    fn attach<'w, 'a>(&'w self, inputs: &'a [Input]) -> Result<Attached<'w, 'a>, StationError> {
        let (mut guards, mut woken) = (Vec::new(), Vec::new());
        for (k, i) in inputs.iter().enumerate() {
            let watched = match i.order {
                Order::Quiet => false,
                Order::Awaited => self.awaited,
                Order::Side | Order::Stream => true,
            };
            if watched {
                guards.push(
                    self.waitset
                        .attach_notification(i.sub.listener())
                        .map_err(|e| StationError::WaitSet(format!("{e:?}")))?,
                );
                woken.push(k);
            }
        }
        let wake =
            shutdown::attach(&self.waitset).map_err(|e| StationError::WaitSet(format!("{e:?}")))?;
        Ok(Attached {
            waitset: &self.waitset,
            guards,
            woken,
            _wake: wake,
        })
    }
}

impl Attached<'_, '_> {
    /// Sleeps until a watched listener fires or `timeout` passes; marks the inputs whose
    /// listener fired in `triggered` and counts their wake-ups. Whether termination was
    /// requested.
    fn wait(
        &self,
        timeout: Duration,
        triggered: &mut [bool],
        reader: &mut Reader,
    ) -> Result<bool, StationError> {
        let mut any = false;
        let result = self.waitset.wait_and_process_once_with_timeout(
            |id| {
                for (g, &k) in self.guards.iter().zip(&self.woken) {
                    if id.has_event_from(g) {
                        triggered[k] = true;
                        reader.seen[k].wakes += 1;
                        any = true;
                    }
                }
                CallbackProgression::Continue
            },
            timeout,
        );
        reader.woken += u64::from(any);
        match result {
            Ok(WaitSetRunResult::TerminationRequest) => Ok(true),
            // Any signal interrupts the wait (SIGCONT too): only the latch ends the run.
            Ok(_) => Ok(false),
            Err(e) => Err(StationError::WaitSet(format!("{e:?}"))),
        }
    }
}

impl Reader {
    /// Drains the woken listeners' events and connects new publishers. A publisher that went
    /// is told after the round's reading, so what the handler does about it sees the state
    /// that waited meanwhile (the router's hold on a dead sidecar starts from the newest robot
    /// state, not the one read before the loop slept).
    fn wakeups(&mut self, inputs: &[Input], triggered: &[bool]) {
        for (k, i) in inputs.iter().enumerate() {
            if !triggered[k] {
                continue;
            }
            let w = i.sub.drain_events();
            if w.dead > 0 {
                self.seen[k].dead += w.dead;
                self.gone.push((k, true));
            } else if w.other > 0 {
                self.gone.push((k, false));
            }
            if let Err(e) = i.sub.update_connections() {
                self.receive_errors += 1;
                crate::diag!(Level::Warn, self.who, "{e}");
            }
        }
    }

    fn tell_gone(&mut self, inputs: &[Input], h: &mut dyn Handler) {
        for (k, died) in self.gone.drain(..) {
            let service = inputs[k].sub.service();
            if died {
                crate::diag!(Level::Warn, self.who, "the publisher of {service} died");
            }
            let event = if died {
                "publisher_dead"
            } else {
                "publisher_left"
            };
            h.event(json!({"event": event, "service": service}));
            h.publisher_gone(k, died);
        }
    }

    /// One round's reading: stream inputs one frame each per turn, and before each stream
    /// frame every side input drained. A stream frame is seen waiting first, so the drain that
    /// follows takes every side frame published before it: the order a publisher (or two)
    /// sent them in is the order they are handled in — an episode start or a re-arm published
    /// before a step's chunk is known when the chunk is judged, however the loop was scheduled
    /// (a drain once per turn let a chunk overtake both when the process was preempted
    /// between the drain and the chunk; the router then refused a step of a live episode).
    fn read_round(&mut self, inputs: &[Input], h: &mut dyn Handler) {
        self.drain_side(inputs, h);
        for _ in 0..DRAIN_MAX {
            let mut pulled = 0;
            for (k, i) in inputs.iter().enumerate() {
                // An error falls through to `receive`, which counts and logs it.
                if i.order == Order::Stream && !matches!(i.sub.has_samples(), Ok(false)) {
                    self.drain_side(inputs, h);
                    pulled += self.receive(inputs, k, h, 1);
                }
            }
            if pulled == 0 {
                break;
            }
        }
    }

    fn drain_side(&mut self, inputs: &[Input], h: &mut dyn Handler) {
        for (k, i) in inputs.iter().enumerate() {
            if i.order != Order::Stream {
                self.receive(inputs, k, h, DRAIN_MAX);
            }
        }
    }

    /// Hands up to `max` of input `k`'s pending frames to `h`; returns how many were read.
    fn receive(&mut self, inputs: &[Input], k: usize, h: &mut dyn Handler, max: usize) -> usize {
        let Reader {
            seen,
            trust,
            config,
            who,
            refused,
            ..
        } = self;
        let who = *who;
        let i = &inputs[k];
        let (signal, sub, gate) = (i.signal, &*i.sub, &mut seen[k].gate);
        let result = sub.drain_from(max, &mut |origin, header, payload| {
            let mut log = |info: Option<&PublisherInfo>, v: &Result<(), Untrusted>| {
                let event = json!({
                    "event": if v.is_ok() { "publisher" } else { "publisher_untrusted" },
                    "service": sub.service(),
                    "publisher": info,
                    "why": v.as_ref().err().map(ToString::to_string),
                });
                if let Err(e) = v {
                    crate::diag!(
                        Level::Warn,
                        who,
                        "refused the publisher of {}: {e}",
                        sub.service()
                    );
                    refused.push(event.clone());
                }
                h.event(event);
            };
            if gate.admit(origin, signal, (trust, config), sub, &mut log) {
                h.frame(k, signal, header, payload);
            } else {
                h.refused(k);
            }
        });
        result.unwrap_or_else(|e: ReceiveError| {
            self.receive_errors += 1;
            crate::diag!(Level::Warn, who, "{e}");
            0
        })
    }
}

#[cfg(test)]
mod tests;
