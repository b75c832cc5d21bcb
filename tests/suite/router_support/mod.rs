//! A bench for the router core: a manual clock, the example policy, a LIBERO-style decoding
//! block scaled so that a raw translation value is the tool's speed in m/s (rows of 100 ms,
//! 0.1 m per unit), frame builders, and a sink that records every output in order and checks
//! each against the contract's validators.

#![allow(dead_code)]

pub mod gen;
pub mod oracle;
pub mod record;

use std::sync::Arc;

use ipc_schemas::hash::chunk_digest;
use ipc_schemas::validate::{validate_command, validate_decision, validate_rerun};
use ipc_schemas::*;
use vigil::clock::ManualClock;
use vigil::policy::Policy;
use vigil::router::{
    Alert, AlertKind, CommandSink, DecisionRecord, Expectations, Input, Router, RouterConfig,
};
use vigil::sim::profile::libero_decoding;

pub const POLICY: &str = include_str!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/config/policy.example.toml"
));
pub const PERIOD_NS: u64 = 100_000_000;
pub const MS: u64 = 1_000_000;
/// Where the tool starts: the middle of the workspace, clear of every region.
pub const HOME: [f32; 3] = [0.4, 0.0, 0.3];
pub const ROWS: usize = 5;
pub const EXEC: usize = 5;
pub const DIM: usize = 7;

pub fn policy() -> Policy {
    Policy::from_toml(POLICY, "policy.example.toml").expect("example policy")
}

/// The example policy's regions with other speed limits, m/s and rad/s (the speed zone's
/// 0.05 m/s must stay below `linear`).
pub fn policy_with_speeds(linear: f64, angular: f64) -> Policy {
    let text = POLICY
        .replacen(
            "max_linear_m_s = 0.25 ",
            &format!("max_linear_m_s = {linear:?} "),
            1,
        )
        .replacen(
            "max_angular_rad_s = 1.0 ",
            &format!("max_angular_rad_s = {angular:?} "),
            1,
        );
    let p = Policy::from_toml(&text, "policy.example.toml (speeds changed)").expect("policy");
    assert_eq!(
        (p.speed.max_linear_m_s, p.speed.max_angular_rad_s),
        (linear, angular),
        "the example policy's speed lines changed"
    );
    p
}

/// A raw row; translation values are m/s along each axis, `z_rate` rad/s about z.
pub fn row(v: [f32; 3], z_rate: f32, closed: bool) -> [f32; DIM] {
    // Rotation decodes at 0.1 rad per unit per 100 ms row: one unit is 1 rad/s.
    [
        v[0],
        v[1],
        v[2],
        0.0,
        0.0,
        z_rate,
        if closed { 1.0 } else { -1.0 },
    ]
}

/// `n` identical rows.
pub fn rows(v: [f32; 3], closed: bool, n: usize) -> Vec<[f32; DIM]> {
    vec![row(v, 0.0, closed); n]
}

/// A chunk and its identity, ready to send.
#[derive(Clone, Debug)]
pub struct Frame {
    pub header: ActionHeader,
    pub payload: Vec<u8>,
}

impl Frame {
    pub fn digest(&self) -> u64 {
        chunk_digest(&self.header.common, &self.payload)
    }

    pub fn id(&self) -> (u64, u64, u32, u32) {
        let c = &self.header.common;
        (c.episode, c.step, c.attempt, c.source)
    }
}

/// What a monitor result says.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mon {
    Good,
    /// Only the probe distance triggered; p̂ is the probe's target.
    Distance([f32; 3]),
    Attention,
    Alarm,
    /// A result for another chunk of the same identity.
    WrongDigest,
    /// A NaN score: rejected by validation.
    Nan,
}

pub fn monitor(f: &Frame, kind: Mon) -> MonitorHeader {
    let c = f.header.common;
    let mut m = MonitorHeader {
        common: Common::new(
            Source::try_from(c.source).expect("source"),
            c.episode,
            c.step,
            c.attempt,
        ),
        chunk_digest: f.digest(),
        d_t: 0.01,
        c_t: 0.4,
        lift: 3.0,
        p_hat: [0.5, 0.1, 0.05],
        phase: Phase::Approach.into(),
        valid: Validity::DISTANCE | Validity::ATTENTION,
        ..Default::default()
    };
    m.common.t_capture_ns = c.t_capture_ns;
    match kind {
        Mon::Good => {}
        Mon::Distance(p) => {
            m.d_t = 0.2;
            m.p_hat = p;
            m.triggers = Trigger::DISTANCE;
        }
        Mon::Attention => {
            m.lift = 0.2;
            m.triggers = Trigger::ATTENTION;
        }
        Mon::Alarm => {
            m.safe_alarm = 1;
            m.safe_score = 0.9;
            m.valid |= Validity::SAFE;
            m.triggers = Trigger::SAFE;
        }
        Mon::WrongDigest => m.chunk_digest ^= 1,
        Mon::Nan => m.lift = f32::NAN,
    }
    m
}

/// One output of the router.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    Command(CommandHeader, Vec<f32>),
    Rerun(RerunHeader),
    Decision(DecisionRecord),
    Alert(Alert),
}

/// Records outputs; every header must pass the contract's validation.
#[derive(Default)]
pub struct Rec {
    pub events: Vec<Event>,
}

impl CommandSink for Rec {
    fn command(&mut self, header: &CommandHeader, chunk: &[f32]) {
        let bytes: Vec<u8> = chunk.iter().flat_map(|v| v.to_le_bytes()).collect();
        let any = Expect {
            source: None,
            model_id: None,
        };
        validate_command(header, &bytes, &Limits::default(), &any).expect("command header");
        self.events.push(Event::Command(*header, chunk.to_vec()));
    }
    fn rerun(&mut self, header: &RerunHeader) {
        let any = Expect {
            source: None,
            model_id: None,
        };
        validate_rerun(header, &[], &any).expect("rerun header");
        self.events.push(Event::Rerun(*header));
    }
    fn decision(&mut self, record: &DecisionRecord) {
        let any = Expect {
            source: None,
            model_id: None,
        };
        validate_decision(&record.to_header(), &[], &any).expect("decision header");
        self.events.push(Event::Decision(*record));
    }
    fn alert(&mut self, alert: &Alert) {
        self.events.push(Event::Alert(*alert));
    }
}

/// The router with its clock, inputs and outputs.
pub struct Bench {
    pub clock: Arc<ManualClock>,
    pub router: Router,
    pub out: Rec,
    pub tool: [f32; 3],
    /// The tool's orientation, x, y, z, w.
    pub quat: [f32; 4],
    pub closed: bool,
    pub episode: u64,
}

pub fn context(episode: u64, source: Source) -> ContextHeader {
    let mut decoding = libero_decoding(DeltaFrame::Base, 0.0);
    decoding.translation_scale_m = 0.1;
    ContextHeader {
        common: Common::new(source, episode, 0, 0),
        decoding,
        ..Default::default()
    }
}

impl Bench {
    pub fn new(cfg: RouterConfig) -> Bench {
        Bench::with(cfg, Expectations::default())
    }

    pub fn with(cfg: RouterConfig, expect: Expectations) -> Bench {
        Bench::with_policy(cfg, expect, &policy())
    }

    pub fn with_policy(cfg: RouterConfig, expect: Expectations, policy: &Policy) -> Bench {
        let clock = Arc::new(ManualClock::new(1_000_000_000));
        let router = Router::new(cfg, policy, clock.clone(), expect).expect("router");
        let mut b = Bench {
            clock,
            router,
            out: Rec::default(),
            tool: HOME,
            quat: [0.0, 0.0, 0.0, 1.0],
            closed: false,
            episode: 1,
        };
        b.start_episode(1, 1);
        b
    }

    pub fn feed(&mut self, input: Input<'_>) {
        self.router.handle(input, &mut self.out);
    }

    pub fn now(&self) -> u64 {
        use vigil::clock::Clock;
        self.clock.now_ns()
    }

    /// Moves the clock on and ticks.
    pub fn advance(&mut self, ns: u64) {
        self.clock.advance(ns);
        self.feed(Input::Tick);
    }

    /// Moves the clock on in 10 ms steps, the controller reporting the tool at each (100 Hz),
    /// ticking after each report.
    pub fn advance_reporting(&mut self, ns: u64) {
        let mut left = ns;
        while left > 0 {
            let dt = left.min(10 * MS);
            self.clock.advance(dt);
            left -= dt;
            self.robot_state();
            self.feed(Input::Tick);
        }
    }

    pub fn start_episode(&mut self, episode: u64, instruction_id: u64) {
        self.episode = episode;
        let h = EpisodeHeader {
            common: Common::new(Source::None, episode, 0, 0),
            event: EpisodeEvent::Start.into(),
            instruction_id,
            task_id: 1,
            ..Default::default()
        };
        self.feed(Input::Episode(&h));
        for source in [Source::Base, Source::Strong] {
            let c = context(episode, source);
            self.feed(Input::Context {
                header: &c,
                payload: &[],
            });
        }
    }

    /// The robot controller reports the tool now.
    pub fn robot_state(&mut self) {
        self.robot_state_at(self.now());
    }

    /// A report of the tool stamped `t_ns`, read now (a state that waited to be read).
    pub fn robot_state_at(&mut self, t_ns: u64) {
        let mut common = Common::new(Source::None, 0, 0, 0);
        common.t_capture_ns = t_ns;
        let h = RobotStateHeader {
            common,
            t_state_ns: t_ns,
            ee_pose: Pose {
                position: self.tool,
                quat_xyzw: self.quat,
            },
            gripper: 0.08,
            gripper_closed: u32::from(self.closed),
            ..Default::default()
        };
        self.feed(Input::RobotState(&h));
    }

    pub fn operator(&mut self, command: OperatorCommand) {
        let h = OperatorHeader {
            common: Common::new(Source::None, 0, 0, 0),
            command: command.into(),
            operator_id: 1,
        };
        self.feed(Input::Operator(&h));
    }

    /// A chunk captured now.
    pub fn frame(&self, step: u64, attempt: u32, source: Source, raw: &[[f32; DIM]]) -> Frame {
        let payload: Vec<u8> = raw.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        let mut common = Common::new(source, self.episode, step, attempt);
        common.t_capture_ns = self.now();
        common.t_publish_ns = self.now();
        common.payload_len = payload.len() as u64;
        let header = ActionHeader {
            common,
            chunk_len: raw.len() as u32,
            exec_horizon: raw.len().min(EXEC) as u32,
            action_dim: DIM as u32,
            action_space: ActionSpace::DeltaEe.into(),
            dtype: Dtype::F32.into(),
            control_period_ns: PERIOD_NS,
            actions_offset: 0,
            actions_bytes: payload.len() as u64,
            ..Default::default()
        };
        Frame { header, payload }
    }

    /// Sends a chunk, after a fresh robot state (the controller publishes continuously).
    /// A robot report, then the chunk on its own source's service.
    pub fn send(&mut self, f: &Frame) {
        self.robot_state();
        self.arrive(f);
    }

    /// The chunk on its own source's service, with no robot report before it.
    pub fn arrive(&mut self, f: &Frame) {
        self.feed(Input::Action {
            service: Source::try_from(f.header.common.source).expect("source"),
            header: &f.header,
            payload: &f.payload,
        });
    }

    pub fn judge(&mut self, f: &Frame, kind: Mon) {
        let m = monitor(f, kind);
        self.feed(Input::Monitor(&m));
    }

    /// The base model's first attempt at step 0, judged `kind`.
    pub fn first(&mut self, raw: &[[f32; DIM]], kind: Mon) -> Frame {
        self.attempt(0, 0, Source::Base, raw, kind)
    }

    /// Sends a chunk and its monitor result.
    pub fn attempt(
        &mut self,
        step: u64,
        attempt: u32,
        source: Source,
        raw: &[[f32; DIM]],
        kind: Mon,
    ) -> Frame {
        let f = self.frame(step, attempt, source, raw);
        self.send(&f);
        self.judge(&f, kind);
        f
    }

    pub fn take(&mut self) -> Vec<Event> {
        std::mem::take(&mut self.out.events)
    }
}

pub fn decisions(events: &[Event]) -> Vec<DecisionRecord> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::Decision(d) => Some(*d),
            _ => None,
        })
        .collect()
}

pub fn commands(events: &[Event]) -> Vec<(CommandHeader, Vec<f32>)> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::Command(h, c) => Some((*h, c.clone())),
            _ => None,
        })
        .collect()
}

pub fn reruns(events: &[Event]) -> Vec<RerunHeader> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::Rerun(r) => Some(*r),
            _ => None,
        })
        .collect()
}

pub fn alerts(events: &[Event]) -> Vec<AlertKind> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::Alert(a) => Some(a.kind),
            _ => None,
        })
        .collect()
}

/// The only decision among `events`.
pub fn only_decision(events: &[Event]) -> DecisionRecord {
    let d = decisions(events);
    assert_eq!(d.len(), 1, "{events:#?}");
    d[0]
}

/// (stage, outcome) of a decision's trail.
pub fn trail(d: &DecisionRecord) -> Vec<(Stage, StageOutcome)> {
    d.trail
        .as_slice()
        .iter()
        .map(|r| {
            (
                Stage::try_from(r.stage).expect("stage"),
                StageOutcome::try_from(r.outcome).expect("outcome"),
            )
        })
        .collect()
}

/// Speeds (m/s) of the executed rows of a decoded command.
pub fn row_speeds(h: &CommandHeader, chunk: &[f32]) -> Vec<f32> {
    let dt = h.control_period_ns as f32 * 1e-9;
    chunk
        .chunks_exact(h.action_dim as usize)
        .take(h.exec_horizon as usize)
        .map(|r| (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt() / dt)
        .collect()
}
