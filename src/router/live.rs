//! The router core as a live process's handler ([`crate::ipc::station::Handler`]): `vigil
//! router` opens the ports and runs the station's loop; everything it does with a frame is
//! here, so it runs — and is tested — without iceoryx2.
//!
//! Data flow: each admitted frame's header is read (a header of the wrong size is counted,
//! never trusted), handed to the [`Router`] with its payload in place, and what the core
//! emits goes to the process's [`Outputs`]: commands, re-run requests and one `decision`
//! header per step, which carries the alert raised since the previous decision. A `monitor`
//! publisher that died or left is the sidecar's death (`Input::SidecarDead`: nothing is
//! approved until a result judges an attempt begun after it); a gone VLA is only counted, its
//! steps time out into safe stops. Latencies are taken per command: the decision path (the
//! judging result's arrival → command published), the whole step (its first frame's arrival →
//! command) and the observation's age (capture → command).

use ipc_schemas::{
    ActionHeader, CommandHeader, ContextHeader, DecisionHeader, EpisodeHeader, MonitorHeader,
    OperatorHeader, RerunHeader, RobotStateHeader, Signal, Source, TruthHeader,
};
use serde::Serialize;

use super::{risky, Alert, CommandSink, DecisionRecord, Input, Router};
use crate::clock::monotonic_ns;
use crate::ipc::station::Handler;
use crate::latency::{Latency, ROUTER_STAGES};

/// What an input of the station carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Feed {
    Action(Source),
    Monitor(Source),
    Context,
    RobotState,
    Episode,
    Operator,
    Truth,
}

impl Feed {
    /// The signal of the feed's service.
    pub fn signal(self) -> Signal {
        match self {
            Feed::Action(_) => Signal::Action,
            Feed::Monitor(_) => Signal::Monitor,
            Feed::Context => Signal::Context,
            Feed::RobotState => Signal::RobotState,
            Feed::Episode => Signal::Episode,
            Feed::Operator => Signal::Operator,
            Feed::Truth => Signal::Truth,
        }
    }
}

/// Where the router's outputs go (the process's publishers, or a test's record).
pub trait Outputs {
    /// A command: H × d_a f32 in decoded metric units.
    fn command(&mut self, h: &CommandHeader, chunk: &[f32]);
    fn rerun(&mut self, h: &RerunHeader);
    /// The step's decision as the contract carries it, and the core's record of it.
    fn decision(&mut self, h: &DecisionHeader, record: &DecisionRecord);
    fn alert(&mut self, a: &Alert);
    /// A JSON event for the process's stdout.
    fn event(&mut self, event: serde_json::Value);
    /// Once per stats period.
    fn interval(&mut self, _live: &mut LiveStats<'_>, _start_ns: u64, _end_ns: u64) {}
}

/// Frames the adapter itself turned away, before the core saw them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Turned {
    /// Frames handed over in total.
    pub frames: u64,
    /// Header bytes of the wrong size.
    pub header_size: u64,
    /// From a publisher the trust rules refuse.
    pub untrusted: u64,
    /// The sidecar's `monitor` publisher died or left.
    pub sidecar_gone: u64,
    /// A VLA's `action` publisher died or left.
    pub vla_gone: u64,
}

/// What the stats period reads.
pub struct LiveStats<'a> {
    pub router: &'a Router,
    pub turned: Turned,
    pub latency: &'a mut Latency<3>,
    pub receive_errors: u64,
}

/// Arrival times of the step in progress, for the latency stages.
#[derive(Clone, Copy, Debug, Default)]
struct Arrivals {
    /// (episode, step) and when its first frame arrived.
    first: Option<((u64, u64), u64)>,
    /// (episode, step) and when the latest result for it arrived.
    result: Option<((u64, u64), u64)>,
}

/// The router core behind a station.
pub struct Live<O: Outputs> {
    router: Router,
    feeds: Vec<Feed>,
    out: O,
    latency: Latency<3>,
    arrivals: Arrivals,
    turned: Turned,
    /// The alert raised since the last decision.
    alert: Option<Alert>,
    held: Held,
}

/// A command the core produced, held until its step's decision has gone out.
struct Held {
    header: Option<CommandHeader>,
    /// Preallocated for the largest chunk the contract's limits admit.
    chunk: Vec<f32>,
}

/// The core's outputs, stamped and passed on. A step's decision goes out before its command:
/// the VLA's next step follows the command, and the sidecar must have the decision (which
/// attempt advances the SAFE history) before that step's features, whatever the order it
/// reads them in — so the verdict depends on the frames, not on the read order.
struct Stamp<'a, O: Outputs> {
    out: &'a mut O,
    latency: &'a mut Latency<3>,
    arrivals: Arrivals,
    alert: &'a mut Option<Alert>,
    held: &'a mut Held,
}

impl<O: Outputs> Stamp<'_, O> {
    /// Sends the held command, if any.
    fn release(&mut self) {
        if let Some(h) = self.held.header.take() {
            let chunk = std::mem::take(&mut self.held.chunk);
            self.send(&h, &chunk);
            self.held.chunk = chunk;
        }
    }

    fn send(&mut self, h: &CommandHeader, chunk: &[f32]) {
        self.out.command(h, chunk);
        let now = monotonic_ns();
        let step = (h.common.episode, h.common.step);
        if let Some((_, t)) = self.arrivals.result.filter(|r| r.0 == step) {
            self.latency.record_stage(0, now.saturating_sub(t));
        }
        if let Some((_, t)) = self.arrivals.first.filter(|f| f.0 == step) {
            self.latency.record_stage(1, now.saturating_sub(t));
        }
        if h.common.t_capture_ns > 0 {
            self.latency
                .record_stage(2, now.saturating_sub(h.common.t_capture_ns));
        }
    }
}

impl<O: Outputs> CommandSink for Stamp<'_, O> {
    fn command(&mut self, h: &CommandHeader, chunk: &[f32]) {
        self.release();
        if chunk.len() > self.held.chunk.capacity() {
            // Above the contract's limits (never from the core): sent at once, not held.
            return self.send(h, chunk);
        }
        self.held.chunk.clear();
        self.held.chunk.extend_from_slice(chunk);
        self.held.header = Some(*h);
    }

    fn rerun(&mut self, h: &RerunHeader) {
        self.out.rerun(h);
    }

    fn decision(&mut self, record: &DecisionRecord) {
        let mut h = record.to_header();
        if let Some(a) = self.alert.take() {
            h.alert = a.kind.code().into();
        }
        self.out.decision(&h, record);
        self.release();
    }

    fn alert(&mut self, alert: &Alert) {
        *self.alert = Some(*alert);
        self.out.alert(alert);
    }
}

/// The largest chunk a command carries: the contract's default limit on chunk length times
/// its largest action dimension.
const MAX_CHUNK_FLOATS: usize = 1024 * ipc_schemas::MAX_ACTION_DIM;

fn header<H: bytemuck::Pod>(bytes: &[u8]) -> Option<H> {
    bytemuck::try_pod_read_unaligned(bytes).ok()
}

impl<O: Outputs> Live<O> {
    /// `feeds[k]` says what the station's input `k` carries.
    pub fn new(router: Router, feeds: Vec<Feed>, out: O) -> Self {
        Live {
            router,
            feeds,
            out,
            latency: Latency::new(&ROUTER_STAGES),
            arrivals: Arrivals::default(),
            turned: Turned::default(),
            alert: None,
            held: Held {
                header: None,
                chunk: Vec::with_capacity(MAX_CHUNK_FLOATS),
            },
        }
    }

    pub fn router(&self) -> &Router {
        &self.router
    }

    pub fn outputs(&self) -> &O {
        &self.out
    }

    pub fn outputs_mut(&mut self) -> &mut O {
        &mut self.out
    }

    pub fn turned(&self) -> Turned {
        self.turned
    }

    pub fn latency(&self) -> &Latency<3> {
        &self.latency
    }

    /// Feeds one input to the core.
    pub fn handle(&mut self, input: Input<'_>) {
        let mut sink = Stamp {
            out: &mut self.out,
            latency: &mut self.latency,
            arrivals: self.arrivals,
            alert: &mut self.alert,
            held: &mut self.held,
        };
        self.router.handle(input, &mut sink);
        // A command without a decision in the same call (a hold) goes out now.
        sink.release();
    }

    fn note_arrival(&mut self, episode: u64, step: u64, result: bool) {
        let now = monotonic_ns();
        let id = (episode, step);
        if self.arrivals.first.is_none_or(|f| f.0 != id) {
            self.arrivals.first = Some((id, now));
        }
        if result {
            self.arrivals.result = Some((id, now));
        }
    }

    /// One frame of a feed, as its header and payload bytes.
    pub fn frame(&mut self, feed: Feed, h: &[u8], payload: &[u8]) {
        self.turned.frames += 1;
        macro_rules! read {
            ($H:ty) => {
                match header::<$H>(h) {
                    Some(x) => x,
                    None => {
                        self.turned.header_size += 1;
                        return;
                    }
                }
            };
        }
        match feed {
            Feed::Action(service) => {
                let a = read!(ActionHeader);
                self.note_arrival(a.common.episode, a.common.step, false);
                self.handle(Input::Action {
                    service,
                    header: &a,
                    payload,
                });
            }
            Feed::Monitor(_) => {
                let m = read!(MonitorHeader);
                self.note_arrival(m.common.episode, m.common.step, true);
                self.handle(Input::Monitor(&m));
            }
            Feed::Context => {
                let c = read!(ContextHeader);
                self.handle(Input::Context {
                    header: &c,
                    payload,
                });
            }
            Feed::RobotState => {
                let r = read!(RobotStateHeader);
                self.handle(Input::RobotState(&r));
            }
            Feed::Episode => {
                let e = read!(EpisodeHeader);
                self.handle(Input::Episode(&e));
            }
            Feed::Operator => {
                let o = read!(OperatorHeader);
                self.handle(Input::Operator(&o));
            }
            Feed::Truth => {
                let t = read!(TruthHeader);
                self.handle(Input::Truth {
                    episode: t.common.episode,
                    step: t.common.step,
                    risky: risky(&t),
                });
            }
        }
    }
}

impl<O: Outputs> Handler for Live<O> {
    fn frame(&mut self, k: usize, _signal: Signal, header: &[u8], payload: &[u8]) {
        if let Some(&feed) = self.feeds.get(k) {
            Live::frame(self, feed, header, payload);
        }
    }

    fn refused(&mut self, _k: usize) {
        self.turned.untrusted += 1;
    }

    fn publisher_gone(&mut self, k: usize, _died: bool) {
        match self.feeds.get(k) {
            Some(Feed::Monitor(_)) => {
                self.turned.sidecar_gone += 1;
                self.handle(Input::SidecarDead);
            }
            Some(Feed::Action(source)) => {
                self.turned.vla_gone += 1;
                let source = source.as_str();
                crate::diag!(
                    crate::diag::Level::Warn,
                    "vigil-router",
                    "the {source} model's action publisher is gone: {}",
                    if source == "base" {
                        "no new step can begin, the step in progress ends at its deadline, and the controller holds once the last command's valid-until passes"
                    } else {
                        "the stronger model's stage will time out"
                    }
                );
                self.out.event(serde_json::json!({
                    "event": "vla_gone",
                    "source": source,
                    "why": "no chunk can arrive: nothing is approved, the robot holds at valid-until",
                }));
            }
            _ => {}
        }
    }

    fn next_deadline_ns(&self) -> Option<u64> {
        self.router.next_deadline_ns()
    }

    fn after_round(&mut self) {
        self.handle(Input::Tick);
    }

    fn interval(&mut self, start_ns: u64, end_ns: u64, receive_errors: u64) {
        let mut stats = LiveStats {
            router: &self.router,
            turned: self.turned,
            latency: &mut self.latency,
            receive_errors,
        };
        self.out.interval(&mut stats, start_ns, end_ns);
        self.latency.end_interval();
    }

    fn finish(&mut self) {
        self.handle(Input::Tick);
    }

    fn event(&mut self, event: serde_json::Value) {
        self.out.event(event);
    }
}
