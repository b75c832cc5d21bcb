//! Properties of the router core over arbitrary input sequences (proptest): chunks of any
//! speed, direction, rotation and grasp in any action space (deltas in the base or EE frame,
//! absolute poses, switched by context changes) from poses and orientations near every
//! region; a robot that moves, a controller that falls silent, robot states from the future or
//! from long ago; attempts and sources out of order, on the wrong service, duplicated, stale or
//! late, observations captured long before they arrive; monitor results good, triggered (by
//! bits or only by reasons), alarmed (by the stronger model too), NaN, with scores missing, for
//! another chunk or thresholds version, early (before their attempt began) or late; operator
//! commands, episodes started, ended, never started or revisited, with authorised or
//! unauthorised instructions; a dying sidecar; any `require_*` flags. After every input:
//! - every approved command — from any stage or source, the fallback included — satisfies the
//!   policy on every row, checked by an independent f64 oracle from where the robot truly is;
//! - every approved command answers an observation of the started, authorised episode, no
//!   older than the cap, with the controller's last word fresh and true;
//! - a monitored chunk is approved only on a result of its identity and digest that arrived
//!   after its attempt began and before its deadline and found nothing; the fallback only on
//!   such a result that found nothing, or only the distance with good attention;
//! - nothing is approved for a step after a SAFE alarm for it, nor after the sidecar died
//!   until a result for an attempt begun since then arrived;
//! - every safe stop holds the tool where it truly is; nothing is commanded while latched;
//! - every step that began — a valid first chunk of the started episode, after its last
//!   step — ends in exactly one decision, and no other step gets one.

use crate::router_support;

use crate::router_support::gen::*;
use crate::router_support::oracle;
use crate::router_support::record;

use std::collections::{HashMap, HashSet};

use ipc_schemas::*;
use oracle::{Pose, Space};
use proptest::prelude::*;
use record::{key_of, Oracle};
use router_support::*;
use vigil::router::Input;

#[derive(Clone, Copy, Debug)]
enum MonKind {
    Good,
    Distance,
    Attention,
    DistanceAndAttention,
    DistanceLowLift,
    NoAttention,
    NoDistance,
    WithSafe,
    ReasonOnly,
    Alarm,
    Nan,
    WrongDigest,
    OtherThresholds,
}

#[derive(Clone, Copy, Debug)]
enum Fault {
    Corrupt,
    WrongService,
}

#[derive(Clone, Debug)]
enum Op {
    /// The next step's first chunk, captured `latency` ms before it arrives, and perhaps its
    /// monitor result; a faulty one (corrupt, or on the stronger model's service) must begin
    /// nothing.
    NextStep(Spec, u16, Option<MonKind>, Option<Fault>),
    /// An answer to the latest `rerun` request: its chunk, and perhaps its monitor result.
    Answer {
        spec: Spec,
        kind: Option<MonKind>,
        corrupt: bool,
    },
    Chunk {
        attempt: u32,
        strong: bool,
        spec: Spec,
        corrupt: bool,
        wrong_service: bool,
    },
    /// The previous step's first chunk again.
    Stale(Spec),
    Monitor {
        attempt: u32,
        strong: bool,
        kind: MonKind,
    },
    /// A good result for the next re-run, before anyone asked for it; a later answer reuses
    /// its chunk (so the digest matches).
    Prejudge(Spec),
    /// Time passes; the controller is silent.
    Advance(u64),
    /// Time passes; the controller reports every 10 ms.
    Report(u64),
    /// The arm moves to another pose and orientation (and the controller says so).
    Move(u8, u8),
    /// A robot state that lies about its time and pose: from the future, or from long ago.
    Bogus {
        future: bool,
    },
    Operator(OperatorCommand),
    NewEpisode {
        authorised: bool,
        announced: bool,
    },
    EndEpisode,
    /// An earlier episode is started again and its steps counted from 0.
    Revisit,
    /// The context changes: the action space, and perhaps a gripper range so wide that
    /// decoding overflows.
    Context(Space, bool),
    SidecarDead,
}

fn mon_kind() -> impl Strategy<Value = MonKind> {
    use MonKind as M;
    prop_oneof![
        16 => Just(M::Good),
        4 => Just(M::Distance),
        4 => Just(M::Attention),
        1 => Just(M::DistanceAndAttention),
        1 => Just(M::DistanceLowLift),
        1 => Just(M::NoAttention),
        1 => Just(M::NoDistance),
        1 => Just(M::WithSafe),
        1 => Just(M::ReasonOnly),
        1 => Just(M::Alarm),
        1 => Just(M::Nan),
        2 => Just(M::WrongDigest),
        1 => Just(M::OtherThresholds),
    ]
}

fn op(shadow_ops: bool) -> impl Strategy<Value = Op> {
    let operator = if shadow_ops {
        prop_oneof![
            6 => Just(OperatorCommand::Rearm),
            1 => Just(OperatorCommand::Stop),
            2 => Just(OperatorCommand::ShadowOn),
            2 => Just(OperatorCommand::ShadowOff)
        ]
        .boxed()
    } else {
        prop_oneof![9 => Just(OperatorCommand::Rearm), 1 => Just(OperatorCommand::Stop)].boxed()
    };
    let latency = prop_oneof![4 => Just(0u16), 2 => 0u16..150, 1 => 150u16..700];
    let kind = || prop::option::weighted(0.8, mon_kind());
    prop_oneof![
        60 => (spec(), latency, kind(), prop::option::weighted(0.05, prop_oneof![
                Just(Fault::Corrupt), Just(Fault::WrongService)]))
            .prop_map(|(s, l, k, f)| Op::NextStep(s, l, k, f)),
        80 => (spec(), kind(), prop::bool::weighted(0.05))
            .prop_map(|(spec, kind, corrupt)| Op::Answer { spec, kind, corrupt }),
        15 => (0u32..3, prop::bool::weighted(0.3), spec(), prop::bool::weighted(0.05),
               prop::bool::weighted(0.1))
            .prop_map(|(attempt, strong, spec, corrupt, wrong_service)| Op::Chunk {
                attempt, strong, spec, corrupt, wrong_service
            }),
        4 => spec().prop_map(Op::Stale),
        30 => (0u32..3, prop::bool::weighted(0.2), mon_kind())
            .prop_map(|(attempt, strong, kind)| Op::Monitor { attempt, strong, kind }),
        4 => spec().prop_map(Op::Prejudge),
        15 => prop_oneof![0u64..5, 5u64..40, 40u64..400].prop_map(Op::Advance),
        30 => prop_oneof![0u64..40, 40u64..400].prop_map(Op::Report),
        6 => (0u8..5, 0u8..3).prop_map(|(p, q)| Op::Move(p, q)),
        4 => any::<bool>().prop_map(|future| Op::Bogus { future }),
        20 => operator.prop_map(Op::Operator),
        4 => (prop::bool::weighted(0.9), prop::bool::weighted(0.85))
            .prop_map(|(authorised, announced)| Op::NewEpisode { authorised, announced }),
        2 => Just(Op::EndEpisode),
        2 => Just(Op::Revisit),
        4 => (prop_oneof![Just(Space::DeltaBase), Just(Space::DeltaEe), Just(Space::Absolute)],
              prop::bool::weighted(0.1))
            .prop_map(|(space, wide)| Op::Context(space, wide)),
        1 => Just(Op::SidecarDead),
    ]
}

fn monitor_of(f: &Frame, kind: MonKind, pose: [f32; 3]) -> MonitorHeader {
    use MonKind as M;
    let p_hat = [pose[0] + 0.05, pose[1], pose[2]];
    let base = match kind {
        M::Distance | M::DistanceAndAttention | M::DistanceLowLift => Mon::Distance(p_hat),
        M::Attention => Mon::Attention,
        M::Alarm => Mon::Alarm,
        M::Nan => Mon::Nan,
        M::WrongDigest => Mon::WrongDigest,
        _ => Mon::Good,
    };
    let mut m = monitor(f, base);
    match kind {
        M::DistanceAndAttention => {
            m.lift = 0.2;
            m.triggers |= Trigger::ATTENTION;
        }
        M::DistanceLowLift => m.lift = 0.8,
        M::NoAttention => m.valid &= !Validity::ATTENTION,
        M::NoDistance => m.valid &= !Validity::DISTANCE,
        M::WithSafe => {
            m.valid |= Validity::SAFE;
            m.safe_score = 0.1;
        }
        M::ReasonOnly => m.reasons = Reason::ATTENTION_LOW,
        M::OtherThresholds => m.thresholds_version = 1,
        _ => {}
    }
    m
}

/// The harness: the bench, what it sent, and the oracle.
struct Run {
    b: Bench,
    o: Oracle,
    step: Option<u64>,
    sent: HashMap<(u32, u32), Frame>,
    prejudged: Option<Frame>,
    latest_rerun: Option<RerunHeader>,
    episodes: u64,
}

impl Run {
    fn pose(&self) -> Pose {
        Pose {
            position: self.b.tool,
            quat: self.b.quat,
            closed: self.b.closed,
        }
    }

    /// Feeds one input and checks what it made the router do, at the time it did it.
    fn feed(&mut self, input: Input<'_>) {
        self.b.feed(input);
        self.flush();
    }

    fn flush(&mut self) {
        let ev = self.b.take();
        self.latest_rerun = reruns(&ev).last().copied().or(self.latest_rerun);
        let t = self.b.now();
        self.o.observe(t, ev);
    }

    /// The controller reports the truth now.
    fn report(&mut self) {
        let t = self.b.now();
        self.o.reports.push((t, t, self.pose(), true));
        self.b.robot_state();
        self.flush();
    }

    fn report_for(&mut self, ms: u64) {
        let mut left = ms * MS;
        while left > 0 {
            let dt = left.min(10 * MS);
            self.b.clock.advance(dt);
            left -= dt;
            self.report();
        }
        self.feed(Input::Tick);
    }

    fn frame(&self, step: u64, attempt: u32, source: Source, s: &Spec) -> Frame {
        let mut f = self
            .b
            .frame(step, attempt, source, &raw(s, self.o.space, self.pose()));
        f.header.exec_horizon = u32::from(s.exec);
        if self.o.space == Space::Absolute {
            f.header.action_space = ActionSpace::AbsoluteEe.into();
        }
        f
    }

    /// Sends a chunk (after a true robot state) on `service`.
    fn send(&mut self, f: &Frame, service: Source, valid: bool) {
        self.report();
        let t = self.b.now();
        let c = f.header.common;
        if valid && service == Source::try_from(c.source).expect("source") {
            self.o.frames.push((t, key_of(&c), f.digest()));
            if c.attempt == 0 && c.source == u32::from(Source::Base) {
                self.o.first_chunk(t, c.episode, c.step);
            }
        }
        self.feed(Input::Action {
            service,
            header: &f.header,
            payload: &f.payload,
        });
    }

    fn judge(&mut self, f: &Frame, kind: MonKind) {
        let m = monitor_of(f, kind, self.b.tool);
        self.o.monitors.push((self.b.now(), m));
        self.feed(Input::Monitor(&m));
    }

    /// Starts an episode as `Bench::start_episode` does, checking what the start itself made
    /// the router do (a step it ended stops in the old context) before the new contexts come.
    fn start_episode(&mut self, episode: u64, authorised: bool) {
        let h = EpisodeHeader {
            common: Common::new(Source::None, episode, 0, 0),
            event: EpisodeEvent::Start.into(),
            instruction_id: if authorised { 2 } else { 99 },
            task_id: 1,
            ..Default::default()
        };
        self.o.episode = Some((episode, authorised));
        self.feed(Input::Episode(&h));
        self.b.episode = episode;
        self.o.space = Space::DeltaBase;
        for source in [Source::Base, Source::Strong] {
            let c = context(episode, source);
            self.feed(Input::Context {
                header: &c,
                payload: &[],
            });
        }
        self.step = None;
        self.sent.clear();
    }

    fn apply(&mut self, op: Op) {
        match op {
            Op::NextStep(s, latency, kind, fault) => {
                let next = self.step.map_or(0, |s| s + 1);
                self.step = Some(next);
                self.sent.clear();
                self.report();
                let mut f = self.frame(next, 0, Source::Base, &s);
                self.report_for(u64::from(latency));
                self.sent.insert((0, Source::Base.into()), f.clone());
                match fault {
                    None => self.send(&f, Source::Base, true),
                    Some(Fault::Corrupt) => {
                        f.payload[..4].copy_from_slice(&f32::NAN.to_le_bytes());
                        self.send(&f, Source::Base, false);
                    }
                    Some(Fault::WrongService) => self.send(&f, Source::Strong, true),
                }
                if let Some(k) = kind {
                    self.judge(&f, k);
                }
            }
            Op::Answer {
                spec,
                kind,
                corrupt,
            } => {
                let Some(r) = self
                    .latest_rerun
                    .filter(|r| Some(r.common.step) == self.step)
                else {
                    return;
                };
                let source = Source::try_from(r.common.source).expect("source");
                let early = self
                    .prejudged
                    .take()
                    .filter(|f| key_of(&f.header.common) == key_of(&r.common));
                let mut f = early
                    .unwrap_or_else(|| self.frame(r.common.step, r.common.attempt, source, &spec));
                if corrupt {
                    f.payload[..4].copy_from_slice(&f32::NAN.to_le_bytes());
                }
                self.sent
                    .entry((r.common.attempt, r.common.source))
                    .or_insert_with(|| f.clone());
                self.send(&f, source, !corrupt);
                if let Some(k) = kind {
                    self.judge(&f, k);
                }
            }
            Op::Chunk {
                attempt,
                strong,
                spec,
                corrupt,
                wrong_service,
            } => {
                let Some(s) = self.step else { return };
                let source = if strong { Source::Strong } else { Source::Base };
                let mut f = self.frame(s, attempt, source, &spec);
                if corrupt {
                    f.payload[..4].copy_from_slice(&f32::NAN.to_le_bytes());
                }
                let service = match (wrong_service, strong) {
                    (false, _) => source,
                    (true, true) => Source::Base,
                    (true, false) => Source::Strong,
                };
                self.sent
                    .entry((attempt, source.into()))
                    .or_insert_with(|| f.clone());
                self.send(&f, service, !corrupt);
            }
            Op::Stale(spec) => {
                let Some(s) = self.step.filter(|s| *s > 0) else {
                    return;
                };
                let f = self.frame(s - 1, 0, Source::Base, &spec);
                self.send(&f, Source::Base, true);
            }
            Op::Monitor {
                attempt,
                strong,
                kind,
            } => {
                let Some(s) = self.step else { return };
                let source = if strong { Source::Strong } else { Source::Base };
                let f = match self.sent.get(&(attempt, source.into())) {
                    Some(f) => f.clone(),
                    None => self.b.frame(s, attempt, source, &rows([0.0; 3], false, 1)),
                };
                self.judge(&f, kind);
            }
            Op::Prejudge(spec) => {
                let Some(s) = self.step else { return };
                let next = self
                    .o
                    .requested
                    .keys()
                    .filter(|k| (k.0, k.1, k.3) == (self.b.episode, s, Source::Base.into()))
                    .map(|k| k.2)
                    .max()
                    .unwrap_or(0)
                    + 1;
                let f = self.frame(s, next, Source::Base, &spec);
                self.judge(&f, MonKind::Good);
                self.prejudged = Some(f);
            }
            Op::Advance(ms) => {
                self.b.clock.advance(ms * MS);
                self.feed(Input::Tick);
            }
            Op::Report(ms) => self.report_for(ms),
            Op::Move(p, q) => {
                self.b.tool = POSES[usize::from(p) % POSES.len()];
                self.b.quat = quat_of_yaw(YAWS[usize::from(q) % YAWS.len()]);
                self.report();
            }
            Op::Bogus { future } => {
                let now = self.b.now();
                let at = if future {
                    now.saturating_add(1_000 * MS)
                } else {
                    now.saturating_sub(1_000 * MS)
                };
                let lie = Pose {
                    position: HOME,
                    quat: [0.0, 0.0, 0.0, 1.0],
                    closed: true,
                };
                let mut common = Common::new(Source::None, 0, 0, 0);
                common.t_capture_ns = at;
                let h = RobotStateHeader {
                    common,
                    t_state_ns: at,
                    ee_pose: ipc_schemas::Pose {
                        position: lie.position,
                        quat_xyzw: lie.quat,
                    },
                    gripper_closed: 1,
                    ..Default::default()
                };
                self.o.reports.push((now, at, lie, false));
                self.feed(Input::RobotState(&h));
            }
            Op::Operator(c) => {
                match c {
                    OperatorCommand::ShadowOn => self.o.shadow = true,
                    OperatorCommand::ShadowOff => self.o.shadow = false,
                    _ => {}
                }
                let h = OperatorHeader {
                    common: Common::new(Source::None, 0, 0, 0),
                    command: c.into(),
                    operator_id: 1,
                };
                self.feed(Input::Operator(&h));
            }
            Op::NewEpisode {
                authorised,
                announced,
            } => {
                self.episodes += 1;
                let ep = 1 + self.episodes;
                if announced {
                    self.start_episode(ep, authorised);
                } else {
                    // The VLA moves on to an episode the operator never started.
                    self.b.episode = ep;
                    self.step = None;
                    self.sent.clear();
                }
            }
            Op::EndEpisode => {
                let ep = self.b.episode;
                let end = EpisodeHeader {
                    common: Common::new(Source::None, ep, 0, 0),
                    event: EpisodeEvent::End.into(),
                    outcome: Outcome::Unknown.into(),
                    judged_by: Judge::Operator.into(),
                    ..Default::default()
                };
                if self.o.episode.is_some_and(|(e, _)| e == ep) {
                    self.o.episode = None;
                }
                self.feed(Input::Episode(&end));
            }
            Op::Revisit => {
                let ep = 1 + self.episodes / 2;
                self.start_episode(ep, true);
            }
            Op::Context(space, wide) => {
                self.o.space = space;
                for source in [Source::Base, Source::Strong] {
                    let c = context_for(self.b.episode, source, space, wide);
                    self.feed(Input::Context {
                        header: &c,
                        payload: &[],
                    });
                }
            }
            Op::SidecarDead => {
                self.o.dead_since.get_or_insert(self.b.now());
                self.feed(Input::SidecarDead);
            }
        }
    }
}

fn run(ops: Vec<Op>, (pose, yaw, space): Setup, (cfg, thresholds, linear): Config) {
    let (b, policy) = bench_for(&cfg, thresholds, linear, pose, yaw);
    let o = Oracle {
        shadow: cfg.shadow,
        cfg,
        thresholds,
        policy,
        space: Space::DeltaBase,
        frames: Vec::new(),
        monitors: Vec::new(),
        reports: Vec::new(),
        episode: Some((1, true)),
        last_step: HashMap::new(),
        started: HashMap::new(),
        requested: HashMap::new(),
        decided: HashSet::new(),
        latched: false,
        dead_since: None,
    };
    let mut r = Run {
        b,
        o,
        step: None,
        sent: HashMap::new(),
        prejudged: None,
        latest_rerun: None,
        episodes: 0,
    };
    r.apply(Op::Context(space, false));
    for op in ops {
        r.apply(op);
    }
    r.b.clock.advance(10_000 * MS);
    r.feed(Input::Tick);
    let open: Vec<_> =
        r.o.started
            .keys()
            .filter(|k| !r.o.decided.contains(k))
            .collect();
    assert!(open.is_empty(), "steps without a decision: {open:?}");
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: crate::common::proptest_cases(1000),
        ..ProptestConfig::default()
    })]

    #[test]
    fn enforcing_router_never_approves_unjudged_or_violating_chunks(
        ops in prop::collection::vec(op(false), 1..80),
        setup in setup(),
        config in configs(),
    ) {
        run(ops, setup, config);
    }

    #[test]
    fn with_shadow_mode_switched_at_random_the_structure_still_holds(
        ops in prop::collection::vec(op(true), 1..80),
        setup in setup(),
        config in configs(),
    ) {
        run(ops, setup, config);
    }
}
