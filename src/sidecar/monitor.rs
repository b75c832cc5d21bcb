//! One source's monitors over its frames, without iceoryx2: the sidecar process feeds every
//! received frame here, in place, and publishes what comes out; tests and replay feed the
//! simulator's frames directly.
//!
//! Data flow, per frame ([`Monitor::frame`]): identity checks (source, schema) → the join
//! ([`super::join`]) finds or opens the attempt's slot → validation against the limits and the
//! loaded `model_id` → the part's own work, as soon as it arrives: `hidden` is pooled and fed
//! to the probe (p̂) and the SAFE head (scored from the history's state, [`super::history`]);
//! `k_vis` and `q_act` fill the attention slot ([`super::action_attention`]); `action` gives the
//! digest and, decoded with the episode's `context` and the step's `robot_state`, the chunk's
//! motion. Whatever has all its inputs then runs — d_t once p̂ and the motion are in, M_t once keys
//! and queries are, c_t once M_t, p̂ and the context are — and a complete attempt is finished
//! ([`super::result::finish`]) and handed to the [`ResultSink`] at once. [`Monitor::poll`] finishes
//! attempts whose deadline passed.
//!
//! A verdict is a function of the frames, never of their arrival order or the machine's load:
//! the robot state and the context an attempt is judged with are chosen by rules over their
//! own timestamps ([`crate::timeline`], [`super::contexts`]), and an attempt whose robot state
//! or context has not arrived yet *waits* for it (`side`) instead of being judged without it;
//! so does its SAFE score (and lift window) while the router has not decided the step before
//! ([`super::history`]). Each arriving `robot_state`, `context` or `decision` resumes the
//! attempts it completes. Only a deadline ends the wait, and then the attempt is
//! `missing_input` (or `features_fallback`), never `safe`. Buffers are sized at
//! start-up from [`Settings`].

use ipc_schemas::validate::*;
use ipc_schemas::*;

use super::action_attention::{ActionAttention, AttentionFrame, SlotAttention};
use super::contexts::Contexts;
use super::history::History;
use super::join::{Closed, Filed, Join, JoinCounters, Key};
use super::lift_median::LiftMedian;
use super::models::Models;
use super::result::{Partial, Thresholds};
use crate::clock::Clock;
use crate::kernels::decode::Motion;
use crate::kernels::geometry::{norm, sub};
use crate::timeline::{NoMatch, Timeline};

mod advance;
mod counters;
mod hidden;
mod raw;
mod scores;
mod side;

pub use counters::MonitorCounts;

pub use super::join::part;

/// How the monitor is sized and timed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Settings {
    /// Frames above these are rejected; buffers are sized for them.
    pub limits: Limits,
    /// Attempts open at once.
    pub slots: usize,
    /// An attempt's deadline after its first frame; None: the control period of the source's
    /// latest action chunk.
    pub deadline_ns: Option<u64>,
    /// The deadline before any action chunk was seen.
    pub initial_deadline_ns: u64,
    /// An attempt's `robot_state` is the latest captured at or before its capture, at most
    /// this much older ([`crate::timeline`]).
    pub robot_tolerance_ns: u64,
    /// Robot states kept (every one: 4096 is 4 s of a 1 kHz controller).
    pub robot_capacity: usize,
}

impl Default for Settings {
    /// OpenVLA and π0 shapes with room; 8 attempts; the contract's 50 ms robot-state
    /// tolerance, 4096 robot states.
    fn default() -> Self {
        Settings {
            limits: Limits {
                max_vis: 1024,
                max_head_dim: 256,
                max_act: 64,
                max_chunk: 64,
                max_dim: 8192,
                ..Limits::default()
            },
            slots: 8,
            deadline_ns: None,
            initial_deadline_ns: 100_000_000,
            robot_tolerance_ns: crate::timeline::TOLERANCE_NS,
            robot_capacity: 4096,
        }
    }
}

/// One attempt's state in its join slot.
pub struct Slot {
    pub partial: Partial,
    /// The identity and capture time of the attempt's first frame.
    common: Common,
    attention: SlotAttention,
    /// The action chunk's raw rows and shape, kept until its motion can be found.
    chunk: Vec<f32>,
    chunk_shape: Option<ChunkShape>,
    /// The executed rows' motion, the tool position it starts from, and whether the gripper
    /// was already closed then (transport: the probe's grasp target is behind).
    motion: Option<(Motion, [f32; 3], bool)>,
    /// Whether the motion was tried (found, or faulted: it is not retried).
    moved: bool,
    /// The attempt's robot state, once the stream has said which it is.
    robot: RobotAt,
    /// Whether c_t was tried (it is not retried after a failure).
    scored: bool,
    /// The SAFE head's features, pooled on arrival and scored once the history can say which
    /// state they follow ([`History::awaits_decision`]); empty without a SAFE head.
    safe_features: Vec<f32>,
    /// While unscored: the features' length and when their frame was published.
    safe_pending: Option<(usize, u64)>,
    /// Arrival of the attempt's latest part.
    last_arrival_ns: u64,
}

/// What an action chunk's header says about its rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct ChunkShape {
    rows: usize,
    exec: usize,
    dim: usize,
}

/// An attempt's robot state, kept in the attempt's preallocated slot (boxing the large
/// variant would allocate per attempt).
#[derive(Clone, Copy, Debug)]
#[allow(clippy::large_enum_variant)]
enum RobotAt {
    /// The stream has not passed the attempt's capture time yet.
    Waiting,
    Found(RobotStateHeader),
    Missing(NoMatch),
}

/// M_t of a finished attempt.
#[derive(Clone, Copy, Debug)]
pub struct MapView<'a> {
    pub layer: u32,
    pub head: u32,
    pub cameras: &'a [CameraTokens],
    /// All cameras' visual keys, as the K block orders them.
    pub map: &'a [f32],
}

/// When a finished attempt's frames came.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Timing {
    pub opened_ns: u64,
    pub last_arrival_ns: u64,
    pub finished_ns: u64,
}

/// Where finished attempts go: the process publishes them, tests collect them.
pub trait ResultSink {
    fn result(&mut self, result: &MonitorHeader, map: Option<MapView<'_>>, how: Closed, t: Timing);
}

/// The frames the monitor reads.
#[derive(Clone, Copy, Debug)]
pub enum Frame<'a> {
    Hidden(&'a HiddenHeader, &'a [u8]),
    KVis(&'a KVisHeader, &'a [u8]),
    QAct(&'a QActHeader, &'a [u8]),
    Action(&'a ActionHeader, &'a [u8]),
    Context(&'a ContextHeader, &'a [u8]),
    RobotState(&'a RobotStateHeader, &'a [u8]),
    Decision(&'a DecisionHeader, &'a [u8]),
}

/// One source's monitors.
pub struct Monitor<C: Clock> {
    models: Models,
    th: Thresholds,
    settings: Settings,
    clock: C,
    join: Join<Slot>,
    /// SAFE states: the head's state, then the running sum, then the latched alarm (0 / 1).
    history: History<Vec<f32>>,
    /// The attention window's lifts, advanced like the SAFE state (approved attempts only).
    lifts: History<LiftMedian>,
    next_state: Vec<f32>,
    attender: Option<ActionAttention>,
    /// The episodes' contexts with their target masks (cameras in table order; empty: Ω is
    /// the region around p̂).
    contexts: Contexts,
    robot: Timeline<RobotStateHeader>,
    pooled: Vec<f32>,
    decoded: Vec<f32>,
    masks: Vec<u8>,
    required: u32,
    control_period_ns: Option<u64>,
    result: MonitorHeader,
    pub counters: MonitorCounts,
}

/// The attempt a frame belongs to. A frame of another source opens nothing (its identity
/// names another model's attempt); a frame of this source stamped with another schema version
/// is attributed to its attempt (the common block's layout is every version's) so that step is
/// judged `rejected_input` for it, not merely missing the part.
fn own_identity(c: &Common, source: Source) -> Result<(Key, bool), &'static str> {
    match Source::try_from(c.source) {
        Ok(s) if s == source => Ok((
            Key {
                episode: c.episode,
                step: c.step,
                attempt: c.attempt,
                source: s,
            },
            c.schema_version == SCHEMA_VERSION,
        )),
        Ok(_) => Err("wrong_source"),
        Err(_) => Err("unknown_code"),
    }
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    norm(sub(a, b))
}

impl<C: Clock> Monitor<C> {
    /// A monitor judging with `models` against `th`, sized by `settings`.
    pub fn new(models: Models, th: Thresholds, settings: Settings, clock: C) -> Monitor<C> {
        let l = settings.limits;
        let mut required = 1 << part::ACTION;
        if models.probe.is_some() {
            required |= 1 << part::PROBE;
        }
        if let Some((safe, _)) = &models.safe {
            let shared = models.probe.as_ref().is_some_and(|p| p.layer == safe.layer);
            required |= 1 << if shared { part::PROBE } else { part::SAFE };
        }
        if models.attention.is_some() {
            required |= (1 << part::K_VIS) | (1 << part::Q_ACT);
        }
        let state_len = models.safe.as_ref().map_or(0, |(m, _)| m.head.state_len());
        let attender = models
            .attention
            .map(|a| ActionAttention::new(a.head, a.n_heads.map(|n| n as usize), &l));
        let blank_common = Common::default();
        let safe_dim = if models.safe.is_some() {
            l.max_dim as usize
        } else {
            0
        };
        Monitor {
            join: Join::new(settings.slots, || Slot {
                partial: Partial::default(),
                common: blank_common,
                attention: SlotAttention::new(&l),
                chunk: vec![0.0; l.max_chunk as usize * MAX_ACTION_DIM],
                chunk_shape: None,
                motion: None,
                moved: false,
                robot: RobotAt::Waiting,
                scored: false,
                safe_features: vec![0.0; safe_dim],
                safe_pending: None,
                last_arrival_ns: 0,
            }),
            history: History::new(vec![0.0; state_len + 2]),
            lifts: History::new(LiftMedian::default()),
            next_state: vec![0.0; state_len + 2],
            attender,
            // Masks are bounded by the visual tokens a K block may hold (more cannot match
            // one), so keeping a context never reallocates.
            contexts: Contexts::new(l.max_vis as usize),
            robot: Timeline::new(
                settings.robot_capacity,
                settings.robot_tolerance_ns,
                RobotStateHeader::default(),
            ),
            pooled: vec![0.0; l.max_dim as usize],
            decoded: vec![0.0; l.max_chunk as usize * MAX_ACTION_DIM],
            masks: vec![0; l.max_vis as usize],
            required,
            control_period_ns: None,
            result: MonitorHeader::default(),
            counters: MonitorCounts::default(),
            models,
            th,
            settings,
            clock,
        }
    }

    pub fn source(&self) -> Source {
        self.models.source
    }

    pub fn models(&self) -> &Models {
        &self.models
    }

    /// The join parts every attempt needs (bits of [`part`]).
    pub fn required(&self) -> u32 {
        self.required
    }

    pub fn join_counters(&self) -> JoinCounters {
        self.join.counters
    }

    /// Open attempts' earliest deadline: when [`Monitor::poll`] must run at the latest.
    pub fn next_deadline(&self) -> Option<u64> {
        self.join.next_deadline()
    }

    /// Files one frame; a completed attempt is handed to `sink` before this returns.
    pub fn frame(&mut self, f: Frame<'_>, sink: &mut dyn ResultSink) {
        self.counters.frames += 1;
        match f {
            Frame::Hidden(h, p) => self.hidden(h, p, sink),
            Frame::KVis(h, p) => self.attention_frame(h, p, sink),
            Frame::QAct(h, p) => self.attention_frame(h, p, sink),
            Frame::Action(h, p) => self.action(h, p, sink),
            Frame::Context(h, p) => {
                let expect = Expect {
                    source: Some(self.source()),
                    model_id: None,
                };
                match validate_context(h, p, &self.settings.limits, &expect) {
                    Ok(mask) if h.common.source == self.source() as u32 => {
                        self.context(h, mask, sink)
                    }
                    Ok(_) => self.counters.reject("wrong_source"),
                    Err(e) => self.counters.reject_frame(&e),
                }
            }
            Frame::RobotState(h, p) => {
                let expect = Expect {
                    source: None,
                    model_id: None,
                };
                match validate_robot_state(h, p, &expect) {
                    Ok(()) => self.robot_state(h, sink),
                    Err(e) => self.counters.reject_frame(&e),
                }
            }
            Frame::Decision(h, p) => {
                let expect = Expect {
                    source: None,
                    model_id: None,
                };
                match validate_decision(h, p, &expect) {
                    Ok(()) => self.decided(h, sink),
                    Err(e) => self.counters.reject_frame(&e),
                }
            }
        }
    }

    fn deadline_ns(&self) -> u64 {
        self.settings
            .deadline_ns
            .or(self.control_period_ns)
            .unwrap_or(self.settings.initial_deadline_ns)
    }

    /// The slot of `c`'s attempt for `part`, opening it (evicting the oldest when full);
    /// None when the frame is not to be used (foreign identity, duplicate, late).
    fn slot(&mut self, c: &Common, part: u8, sink: &mut dyn ResultSink) -> Option<usize> {
        let (key, current) = match own_identity(c, self.source()) {
            Ok(k) => k,
            Err(kind) => {
                self.counters.reject(kind);
                return None;
            }
        };
        let i = self.open(key, c, part, sink)?;
        if !current {
            // The part arrived, and is unusable: the step is judged for it.
            self.rejected_then(
                i,
                &FrameError::SchemaVersion {
                    expected: SCHEMA_VERSION,
                    got: c.schema_version,
                },
                sink,
            );
            return None;
        }
        Some(i)
    }

    /// The slot of attempt `key` with `part` filed, opening it from `c`.
    fn open(&mut self, key: Key, c: &Common, part: u8, sink: &mut dyn ResultSink) -> Option<usize> {
        let now = self.clock.now_ns();
        let deadline = now.saturating_add(self.deadline_ns());
        for _ in 0..2 {
            match self.join.file(key, part, self.required, deadline, now) {
                Filed::Opened(i) => {
                    let s = self.join.state_mut(i);
                    s.partial.clear();
                    s.partial.features_attempt = c.attempt;
                    // The result's own block: this contract's version whatever the frame
                    // said (a frame of another version is judged, and says so in reasons).
                    s.common = Common {
                        schema_version: SCHEMA_VERSION,
                        model_id: 0,
                        t_publish_ns: 0,
                        payload_len: 0,
                        ..*c
                    };
                    s.attention.clear();
                    (s.chunk_shape, s.motion, s.moved) = (None, None, false);
                    (s.scored, s.last_arrival_ns) = (false, now);
                    s.safe_pending = None;
                    s.robot = RobotAt::Waiting;
                    self.match_robot(i);
                    return Some(i);
                }
                Filed::Joined(i) => {
                    self.join.state_mut(i).last_arrival_ns = now;
                    return Some(i);
                }
                Filed::Duplicate(_) | Filed::Late => return None,
                Filed::Full(oldest) => self.publish(oldest, Closed::Evicted, sink),
            }
        }
        None
    }

    fn rejected(&mut self, i: usize, e: &FrameError) {
        self.counters.reject_frame(e);
        self.join.state_mut(i).partial.reasons |= e.reason();
    }

    fn fault(&mut self, i: usize, kind: &'static str, reason: u32) {
        self.counters.reject(kind);
        self.join.state_mut(i).partial.reasons |= reason;
    }

    fn expect(&self, model_id: u64) -> Expect {
        Expect {
            source: Some(self.source()),
            model_id: Some(model_id),
        }
    }

    fn rejected_then(&mut self, i: usize, e: &FrameError, sink: &mut dyn ResultSink) {
        self.rejected(i, e);
        self.advance(i, sink);
    }

    /// `k_vis` or `q_act` of the attention layer: validated, then its head's share prepared.
    fn attention_frame<H: AttentionFrame>(
        &mut self,
        h: &H,
        payload: &[u8],
        sink: &mut dyn ResultSink,
    ) {
        let Some(a) = self.models.attention.filter(|a| a.layer == h.layer()) else {
            self.counters.unused += 1;
            return;
        };
        let Some(i) = self.slot(h.common(), H::PART, sink) else {
            return;
        };
        let t0 = self.clock.now_ns();
        let expect = self.expect(a.model_id);
        let Some(att) = self.attender.as_mut() else {
            return;
        };
        let slot = &mut self.join.state_mut(i).attention;
        match h.feed(payload, (&self.settings.limits, &expect), att, slot) {
            Err(e) => return self.rejected_then(i, &e, sink),
            Ok(Err(_)) => self.fault(i, H::FAULT, Reason::REJECTED_INPUT),
            Ok(Ok(_)) => {}
        }
        self.attention_time(i, t0);
        self.advance(i, sink);
    }

    fn attention_time(&mut self, i: usize, t0: u64) {
        let dt = self.clock.now_ns() - t0;
        let p = &mut self.join.state_mut(i).partial;
        p.compute_ns[1] += dt;
        p.compute_ns[3] += dt;
    }

    fn action(&mut self, h: &ActionHeader, payload: &[u8], sink: &mut dyn ResultSink) {
        let Some(i) = self.slot(&h.common, part::ACTION, sink) else {
            return;
        };
        let t0 = self.clock.now_ns();
        let expect = Expect {
            source: Some(self.source()),
            model_id: self.models.action_model_id,
        };
        let [actions, _] = match validate_action(h, payload, &self.settings.limits, &expect) {
            Ok(s) => s,
            Err(e) => return self.rejected_then(i, &e, sink),
        };
        self.join.state_mut(i).partial.digest = Some(hash::chunk_digest(&h.common, payload));
        self.control_period_ns = Some(h.control_period_ns);
        self.keep_chunk(i, h, actions);
        let dt = self.clock.now_ns() - t0;
        let p = &mut self.join.state_mut(i).partial;
        p.compute_ns[0] += dt;
        p.compute_ns[3] += dt;
        self.advance(i, sink);
    }
}

#[cfg(test)]
mod order_tests;
#[cfg(test)]
mod tests;
