//! `vigil sim`: the simulated VLA (base or stronger model), robot controller and operator as
//! one process publishing on the contract's services — a thin publisher around `vigil::sim`.
//!
//! Per step, at `--hz`: `robot_state`, then `hidden` (every configured layer, pooled) and
//! `k_vis` (attention layers) as after a prefill, then `q_act` and `action` as after the
//! decode, then `truth`. Episodes open with `episode` start and `context`, and close with
//! `episode` end and the outcome. Between steps the process sleeps on its `rerun` listener and
//! answers each request for the current step with a new attempt (same observation + greedy
//! reproduces the chunk bit for bit; a fresh observation or sampling draws anew). The robot
//! executes the first attempt's executed rows, or with `--controller router` only the
//! router's commands (`closed`).
//! With `--role strong` it publishes only the `strong` source's signals, on request: it follows
//! `episode` and `robot_state` to know the scene and the tool, publishes its own `context` for
//! each episode, and answers `rerun` requests.
//! With `--offline` nothing is published: the episodes go straight into a log
//! (`sim_offline`).

use core::time::Duration;

use clap::Args as ClapArgs;
use iceoryx2::prelude::*;
use ipc_schemas::*;
use serde_json::json;
use vigil::clock::monotonic_ns;
use vigil::diag::Level;
use vigil::ipc::tap::AnyPublisher;
use vigil::ipc::{create_node, shutdown, IpcEnv, SignalPublisher, SignalSubscriber};
use vigil::policy::Policy;
use vigil::sim::difficulty::{Difficulty, FROZEN};
use vigil::sim::profile::Profile;
use vigil::sim::robot::episode_frame;
use vigil::sim::signals::{Draw, Generator, StepFrames};
use vigil::sim::world::{advance, success, Episode, World};

use super::emit;
use crate::Failure;

mod closed;
use closed::Closed;
pub use closed::ControllerMode;

/// Which model the process plays.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Role {
    /// The base VLA, and the robot controller and operator.
    Vla,
    /// The stronger model: answers `rerun` requests on the `strong` source.
    Strong,
}

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    pub at: super::Robot,
    /// Shapes and token layout: tiny, openvla or pi0.
    #[arg(long, default_value = "openvla")]
    pub profile: String,
    /// Steps per second (0.001 to 1000).
    #[arg(long, default_value_t = 10.0, value_parser = super::hz)]
    pub hz: f64,
    /// Robot states per second the simulated controller reports between a step's captures,
    /// as a real arm's controller does (100–1000 Hz), besides the one at each capture; 0: only
    /// those. The world moves once per step, so the states between report where it stands;
    /// an --offline log holds only the states at captures (what every step is matched with).
    #[arg(long, default_value_t = 100.0, value_parser = state_hz)]
    pub state_hz: f64,
    /// Episodes to run (0: until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0)]
    pub episodes: u64,
    /// Seed of scenes, failure modes and noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The model to play.
    #[arg(long, value_enum, default_value = "vla")]
    pub role: Role,
    /// Policy file whose limits the violation failure modes break (default: the example
    /// policy, `config/policy.example.toml`).
    #[arg(long)]
    pub policy: Option<std::path::PathBuf>,
    /// Publish hidden states pooled on the VLA side (one row, the default for real VLAs) or
    /// full (every token, so per-role means can be taken).
    #[arg(long, value_enum, default_value = "pooled")]
    pub hidden: HiddenMode,
    /// What the simulated robot executes: `vla` — the VLA's own first attempt (no router);
    /// `router` — only the router's `command`s, holding when none is valid for the step (the
    /// controller's watchdog); the simulated operator then ends an episode the router
    /// stopped and re-arms before the next, and each episode also reports what the VLA alone
    /// would have done.
    #[arg(long, value_enum, default_value = "vla")]
    pub controller: ControllerMode,
    /// Before the first frame, wait until the process whose subscriber ports are named NAME
    /// has subscribed to this process's services (repeatable; `vigil-record`,
    /// `vigil-sidecar`, `vigil-router` are vigil's): until it holds a subscription to at
    /// least one of them and its set of subscriptions has not grown for 500 ms (over two of
    /// `vigil record`'s 200 ms discovery rounds; the sidecar and router subscribe to all they
    /// read at start-up). A consumer subscribes to what it needs only (the sidecar to the
    /// layers its models read), so services it never reads are not waited for; iceoryx2
    /// connects lazily and loses frames sent before a subscriber exists.
    #[arg(long = "wait-for")]
    pub wait_for: Vec<String>,
    /// Seconds to wait for the --wait-for subscribers before giving up (exit 1).
    #[arg(long, default_value_t = 30.0, value_parser = super::seconds)]
    pub wait_timeout: f64,
    /// Keep the ports open this long after the last episode, ms: iceoryx2 subscribers drop a
    /// publisher's undelivered samples once it is gone, so the last frames need time to be read.
    #[arg(long, default_value_t = 500, value_parser = super::millis())]
    pub linger_ms: u64,
    /// Leave `k_vis` and `q_act` out: the attention tensors cost most of a step, and hidden
    /// states, actions and outcomes are the same without them.
    #[arg(long)]
    pub without_attention: bool,
    /// Write the episodes straight into a vigil log (--out) at CPU speed instead of publishing
    /// them: no iceoryx2, no sleeping, the frames `vigil record` would write for a live run of
    /// the same seed, stamped with virtual time (step k of episode e at 1 s + (122 e + k) /
    /// --hz). Needs --episodes; the same arguments give the same file, byte for byte.
    #[arg(long)]
    pub offline: bool,
    /// With --offline: the MCAP file to write (with --rotate-mb, `_0000`, `_0001`… are
    /// inserted before `.mcap`).
    #[arg(long, default_value = "vigil-sim.mcap")]
    pub out: std::path::PathBuf,
    /// With --offline: which tensors to keep, as `vigil record --tensors` (window is for live
    /// triggers and is refused here).
    #[arg(long, value_parser = super::named::<vigil::logfile::recorder::TensorPolicy>(), default_value = "pooled")]
    pub tensors: vigil::logfile::recorder::TensorPolicy,
    /// With --offline: start a new file after this many MB.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=1_000_000_000))]
    pub rotate_mb: Option<u64>,
    /// With --offline: worker threads generating episodes (0: one per core).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=1024))]
    pub jobs: u64,
    /// Off the frozen difficulty, for noise-curve studies only: multiply the hidden states'
    /// noise σ by this (1: the frozen level). The monitors' heads read hidden states, so this
    /// is the noise their curves are drawn against; actions, attention and outcomes keep the
    /// frozen draws. Written to an offline log's metadata when not 1.
    #[arg(long, default_value_t = 1.0, value_parser = noise_scale)]
    pub hidden_noise_scale: f32,
}

/// 0 (no states between captures) or a rate in Hz as `--hz` takes.
fn state_hz(s: &str) -> Result<f64, String> {
    if s.parse::<f64>() == Ok(0.0) {
        return Ok(0.0);
    }
    super::hz(s)
}

/// A finite factor between 0 and 100.
fn noise_scale(s: &str) -> Result<f32, String> {
    super::bounded_f32(s, 0.0, 100.0, "")
}

/// What `hidden` frames carry.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum HiddenMode {
    Pooled,
    Full,
}

struct Ports {
    hidden: Vec<SignalPublisher<HiddenHeader>>,
    k_vis: Vec<SignalPublisher<KVisHeader>>,
    q_act: Vec<SignalPublisher<QActHeader>>,
    action: SignalPublisher<ActionHeader>,
    truth: SignalPublisher<TruthHeader>,
    context: SignalPublisher<ContextHeader>,
    rerun: SignalSubscriber<RerunHeader>,
}

fn open_ports(a: &Args, node: &Node<ipc::Service>, gen: &Generator) -> Result<Ports, Failure> {
    let p = &gen.profile;
    let src = Some(gen.source());
    let open = |signal: Signal, layer: Option<u32>| -> Result<_, Failure> {
        Ok((a.at.service(src, signal, layer)?, gen.max_payload(signal)))
    };
    let (action, action_max) = open(Signal::Action, None)?;
    let mut ports = Ports {
        hidden: Vec::new(),
        k_vis: Vec::new(),
        q_act: Vec::new(),
        action: SignalPublisher::open(node, &action, action_max)?,
        truth: SignalPublisher::open(node, &a.at.service(src, Signal::Truth, None)?, 0)?,
        context: SignalPublisher::open(node, &a.at.service(src, Signal::Context, None)?, 0)?,
        rerun: SignalSubscriber::open(node, &a.at.service(src, Signal::Rerun, None)?)?,
    };
    for &l in &p.hidden_layers {
        let (n, max) = open(Signal::Hidden, Some(l))?;
        ports.hidden.push(SignalPublisher::open(node, &n, max)?);
    }
    // Without attention there are no k_vis/q_act services to offer.
    let layers: &[u32] = if gen.publishes_attention() {
        &p.attention_layers
    } else {
        &[]
    };
    for &l in layers {
        let (k, k_max) = open(Signal::KVis, Some(l))?;
        ports.k_vis.push(SignalPublisher::open(node, &k, k_max)?);
        let (q, q_max) = open(Signal::QAct, Some(l))?;
        ports.q_act.push(SignalPublisher::open(node, &q, q_max)?);
    }
    Ok(ports)
}

impl Ports {
    /// Every publisher, type-erased.
    fn publishers(&self) -> Vec<&dyn AnyPublisher> {
        let mut all: Vec<&dyn AnyPublisher> = Vec::new();
        all.extend(self.hidden.iter().map(|p| p as &dyn AnyPublisher));
        all.extend(self.k_vis.iter().map(|p| p as &dyn AnyPublisher));
        all.extend(self.q_act.iter().map(|p| p as &dyn AnyPublisher));
        all.extend([
            &self.action as &dyn AnyPublisher,
            &self.truth,
            &self.context,
        ]);
        all
    }
}

/// How long a `--wait-for` process's set of subscriptions must stay the same: longer than two
/// discovery rounds of `vigil record` (`vigil::ipc::watch::DISCOVER_EVERY`).
const SETTLED: Duration = Duration::from_millis(500);

/// Waits for each `--wait-for` process to subscribe (see the flag), connects to it, and
/// reports which services it took.
fn wait_for_subscribers(a: &Args, ports: &[&dyn AnyPublisher]) -> Result<(), Failure> {
    if a.wait_for.is_empty() {
        return Ok(());
    }
    let timeout = Duration::from_secs_f64(a.wait_timeout);
    let started = std::time::Instant::now();
    let mut taken = serde_json::Map::new();
    for name in &a.wait_for {
        let (mut count, mut since) = (0, std::time::Instant::now());
        loop {
            let now = ports.iter().filter(|p| p.has_subscriber(name)).count();
            if now != count {
                (count, since) = (now, std::time::Instant::now());
            } else if count > 0 && since.elapsed() >= SETTLED {
                break;
            }
            if started.elapsed() >= timeout {
                return Err(anyhow::anyhow!(
                    "no subscriber named {name} on any of this process's {} services after {:.1} s",
                    ports.len(),
                    started.elapsed().as_secs_f64()
                )
                .into());
            }
            if shutdown::sleep(Duration::from_millis(2)).is_err() {
                return Err(anyhow::anyhow!("terminated while waiting for {name}").into());
            }
        }
        let services: Vec<&str> = ports
            .iter()
            .filter(|p| p.has_subscriber(name))
            .map(|p| p.service())
            .collect();
        taken.insert(name.clone(), json!(services));
    }
    for p in ports {
        // A failure only delays the connection to the next send, which connects again.
        let _ = p.update_connections();
    }
    emit(
        &json!({"event": "subscribers", "names": a.wait_for, "services": taken, "waited_ms": started.elapsed().as_millis() as u64}),
    );
    Ok(())
}

/// Sends with `t_publish_ns` stamped now.
fn send<H: SignalHeader>(
    port: &SignalPublisher<H>,
    header: &H,
    payload: &[u8],
) -> Result<(), Failure> {
    let mut h = *header;
    h.common_mut().t_publish_ns = monotonic_ns();
    port.publish(&h, payload)?;
    Ok(())
}

/// How early the rerun listener's wait ends before a period's end.
const WAIT_SLACK: Duration = Duration::from_millis(3);

fn publish_step(ports: &Ports, f: &StepFrames) -> Result<(), Failure> {
    for (port, (h, p)) in ports.hidden.iter().zip(&f.hidden) {
        send(port, h, p)?;
    }
    for (port, (h, p)) in ports.k_vis.iter().zip(&f.k_vis) {
        send(port, h, p)?;
    }
    for (port, (h, p)) in ports.q_act.iter().zip(&f.q_act) {
        send(port, h, p)?;
    }
    send(&ports.action, &f.action.0, &f.action.1)?;
    send(&ports.truth, &f.truth, &[])
}

/// Answers pending re-run requests for step `world.step` of `ep`, whose observation was
/// captured at `t_capture`; returns how many. A fresh observation is a new capture: the robot's
/// state is published for it first, as a controller would have it at that time, so the
/// attempt's robot state is its own (docs/ARCHITECTURE.md: matched by capture time).
fn answer_reruns(
    ports: &Ports,
    robot: &SignalPublisher<RobotStateHeader>,
    gen: &Generator,
    (ep, world): (&Episode, &World),
    t_capture: u64,
) -> Result<u64, Failure> {
    ports.rerun.drain_events();
    let mut answered = 0;
    while let Some(sample) = ports.rerun.receive()? {
        let r = *sample.header();
        let expect = Expect {
            source: None,
            model_id: None,
        };
        if let Err(e) = validate::validate_rerun(&r, sample.payload(), &expect) {
            vigil::diag!(Level::Warn, "vigil-sim", "rejected a rerun request: {e}");
            continue;
        }
        if r.common.episode != ep.episode || r.common.step != world.step || r.common.attempt == 0 {
            vigil::diag!(Level::Warn, "vigil-sim", "ignored a rerun of episode {} step {} attempt {}: the current step is {} of episode {}", r.common.episode, r.common.step, r.common.attempt, world.step, ep.episode);
            continue;
        }
        let draw = Draw {
            attempt: r.common.attempt,
            fresh_observation: r.observation == u32::from(ObservationMode::Fresh),
            sampling: r.sampling == u32::from(Sampling::Sample),
            sampling_seed: r.seed,
        };
        let t = if draw.fresh_observation {
            let now = monotonic_ns();
            send(robot, &gen.robot_state(world, now), &[])?;
            now
        } else {
            t_capture
        };
        publish_step(ports, &gen.step(ep, world, draw, t))?;
        answered += 1;
    }
    Ok(answered)
}

/// The policy file's text (the built-in example without --policy).
fn policy_text(a: &Args) -> Result<(String, String), Failure> {
    match &a.policy {
        None => Ok((
            vigil::policy::EXAMPLE_PATH.into(),
            vigil::policy::EXAMPLE_TOML.into(),
        )),
        Some(p) => std::fs::read_to_string(p)
            .map(|t| (p.display().to_string(), t))
            .map_err(|e| Failure::usage(anyhow::anyhow!("cannot read {}: {e}", p.display()))),
    }
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let profile = Profile::by_name(&a.profile).map_err(Failure::usage)?;
    let policy = match &a.policy {
        Some(path) => Policy::load(path),
        None => Policy::example(),
    }
    .map_err(Failure::usage)?;
    let difficulty = Difficulty {
        hidden_noise: FROZEN.hidden_noise * a.hidden_noise_scale,
        ..FROZEN
    };
    if a.hidden_noise_scale != 1.0 {
        vigil::diag!(
            Level::Warn,
            "vigil-sim",
            "off the frozen difficulty: hidden-state noise σ {} ({} × the frozen {})",
            difficulty.hidden_noise,
            a.hidden_noise_scale,
            FROZEN.hidden_noise
        );
    }
    let gen = Generator::new(profile, difficulty, a.seed, a.role == Role::Strong, &policy)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let gen = match a.hidden {
        HiddenMode::Pooled => gen,
        HiddenMode::Full => gen.with_full_hidden(),
    };
    let gen = if a.without_attention {
        gen.without_attention()
    } else {
        gen
    };
    if a.offline {
        return super::sim_offline::run(a, &gen, &policy_text(a)?);
    }
    let node = create_node(
        if a.role == Role::Strong {
            "vigil-sim-strong"
        } else {
            "vigil-sim"
        },
        &IpcEnv::from_env(),
    )?
    .node;
    let ports = open_ports(a, &node, &gen)?;
    match a.role {
        Role::Vla => run_vla(a, &node, &gen, &ports),
        Role::Strong => run_strong(a, &node, &gen, &ports),
    }
}

fn run_vla(
    a: &Args,
    node: &Node<ipc::Service>,
    gen: &Generator,
    ports: &Ports,
) -> Result<(), Failure> {
    let robot = SignalPublisher::<RobotStateHeader>::open(
        node,
        &a.at.service(None, Signal::RobotState, None)?,
        0,
    )?;
    let episodes = SignalPublisher::<EpisodeHeader>::open(
        node,
        &a.at.service(None, Signal::Episode, None)?,
        0,
    )?;
    let mut closed = match a.controller {
        ControllerMode::Vla => None,
        ControllerMode::Router => Some(Closed::open(
            node,
            [
                a.at.service(None, Signal::Command, None)?,
                a.at.service(None, Signal::Decision, None)?,
                a.at.service(None, Signal::Operator, None)?,
            ],
            &Episode::draw(a.seed, 0, false, &gen.difficulty, &gen.violations),
        )?),
    };
    let mut all = ports.publishers();
    all.extend([&robot as &dyn AnyPublisher, &episodes]);
    wait_for_subscribers(a, &all)?;
    emit(
        &json!({"event": "ready", "profile": gen.profile.name, "source": gen.source().as_str(), "controller": format!("{:?}", a.controller).to_lowercase()}),
    );
    let period = Duration::from_secs_f64(1.0 / a.hz);
    let state_every = (a.state_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / a.state_hz));
    let (mut steps, mut reruns, mut successes) = (0u64, 0u64, 0u64);
    let mut e = 0;
    // One step's frames, refilled in place every step.
    let mut frames = StepFrames::default();
    // Steps start on a fixed grid, so the time spent between periods (episode starts, the
    // world's advance, timer overshoot) does not stretch the rate.
    let mut tick = std::time::Instant::now();
    'run: while a.episodes == 0 || e < a.episodes {
        let ep = Episode::draw(a.seed, e, false, &gen.difficulty, &gen.violations);
        let mut world = World::start(&ep);
        if let Some(c) = closed.as_mut() {
            c.start(&ep);
        }
        send(&episodes, &episode_frame(&ep, None, monotonic_ns()), &[])?;
        send(&ports.context, &gen.context(&ep, monotonic_ns()), &[])?;
        let mut stopped = None;
        while !world.done(&ep) {
            if shutdown::requested() {
                break 'run;
            }
            // Late subscribers get the kept context and episode frames.
            ports.context.update_connections()?;
            episodes.update_connections()?;
            let t = monotonic_ns();
            send(&robot, &gen.robot_state(&world, t), &[])?;
            let mut next_state = state_every.map(|p| std::time::Instant::now() + p);
            gen.step_into(&ep, &world, Draw::FIRST, t, &mut frames);
            publish_step(ports, &frames)?;
            steps += 1;
            // Sleep on the rerun listener until the period ends, answering requests.
            // The listener's timed wait overshoots by milliseconds near the end of a period
            // (measured: 24 ms steps at 50 Hz), so the last stretch is a plain sleep.
            tick += period;
            let now = std::time::Instant::now();
            if tick + period < now {
                // More than a period late: start again from now rather than burst to catch up.
                tick = now;
            }
            while let Some(left) = tick.checked_duration_since(std::time::Instant::now()) {
                if left.is_zero() {
                    break;
                }
                if shutdown::requested() {
                    break 'run;
                }
                // Bounded slices: a termination request is seen within one (the listener's
                // wait does not wake on it).
                let left = next_state.map_or(left, |n| {
                    left.min(n.saturating_duration_since(std::time::Instant::now()))
                });
                if left < WAIT_SLACK {
                    std::thread::sleep(left);
                } else {
                    ports.rerun.wait((left - WAIT_SLACK).min(shutdown::SLICE));
                }
                reruns += answer_reruns(ports, &robot, gen, (&ep, &world), t)?;
                if let (Some(n), Some(every)) = (next_state.as_mut(), state_every) {
                    let now = std::time::Instant::now();
                    if now >= *n {
                        send(&robot, &gen.robot_state(&world, monotonic_ns()), &[])?;
                        // On a grid, without bursts after a stall.
                        *n = (*n + every).max(now);
                    }
                }
            }
            match closed.as_mut() {
                None => advance(&ep, &mut world, &frames.moves, &gen.difficulty),
                Some(c) => {
                    c.receive(&ep, &world)?;
                    c.step_without(gen, &ep);
                    c.execute(gen, (&ep, &mut world), &frames.moves);
                    if let Some(cause) = c.stopped() {
                        // The operator ends an episode the router stopped.
                        stopped = Some(cause);
                        break;
                    }
                }
            }
        }
        let ok = success(&ep, &world);
        successes += u64::from(ok);
        send(
            &episodes,
            &episode_frame(&ep, Some(ok), monotonic_ns()),
            &[],
        )?;
        let mut event = json!({"event": "episode", "episode": ep.episode, "failure": ep.failure.as_str(), "success": ok, "steps": world.step, "cause": world.cause(&ep).as_str()});
        if let Some(c) = closed.as_mut() {
            event["stopped"] = json!(stopped.map(|s| s.as_str()));
            event["executed"] = json!(c.tally());
            let without = c.finish_without(gen, &ep);
            event["without"] = json!({
                "success": success(&ep, without),
                "cause": without.cause(&ep).as_str(),
                "steps": without.step,
            });
            if stopped.is_some() {
                c.rearm(ep.episode)?;
            }
        }
        emit(&event);
        e += 1;
    }
    let mut summary = json!({"event": "summary", "episodes": e, "steps": steps, "reruns": reruns, "successes": successes});
    if let Some(c) = &closed {
        summary["controller"] = json!(c.controller().counters);
    }
    emit(&summary);
    let _ = shutdown::sleep(Duration::from_millis(a.linger_ms));
    Ok(())
}

fn run_strong(
    a: &Args,
    node: &Node<ipc::Service>,
    gen: &Generator,
    ports: &Ports,
) -> Result<(), Failure> {
    let robot = SignalSubscriber::<RobotStateHeader>::open(
        node,
        &a.at.service(None, Signal::RobotState, None)?,
    )?;
    let episodes =
        SignalSubscriber::<EpisodeHeader>::open(node, &a.at.service(None, Signal::Episode, None)?)?;
    wait_for_subscribers(a, &ports.publishers())?;
    emit(&json!({"event": "ready", "profile": gen.profile.name, "source": gen.source().as_str()}));
    let mut ep = Episode::draw(a.seed, 0, true, &gen.difficulty, &gen.violations);
    let mut world = World::start(&ep);
    // The strong source's own context (decoding, cameras), kept for late subscribers.
    send(&ports.context, &gen.context(&ep, monotonic_ns()), &[])?;
    let mut answered = 0u64;
    // The observation the stronger model answers from: the latest robot state's.
    let mut observed_ns = monotonic_ns();
    while !shutdown::requested() {
        let _ = ports.rerun.wait(shutdown::SLICE);
        while let Some(s) = episodes.receive()? {
            let h = s.header();
            if h.event == u32::from(EpisodeEvent::Start) && h.common.episode != ep.episode {
                ep = Episode::draw(
                    a.seed,
                    h.common.episode,
                    true,
                    &gen.difficulty,
                    &gen.violations,
                );
                world = World::start(&ep);
                send(&ports.context, &gen.context(&ep, monotonic_ns()), &[])?;
            }
        }
        while let Some(s) = robot.receive()? {
            let h = s.header();
            world.tool = h.ee_pose.position;
            world.gripper_closed = h.gripper_closed == 1;
            observed_ns = h.common.t_capture_ns;
        }
        // The stronger model answers for whatever step the router asks about, from the
        // current observation.
        ports.rerun.drain_events();
        while let Some(sample) = ports.rerun.receive()? {
            let r = *sample.header();
            if validate::validate_rerun(
                &r,
                sample.payload(),
                &Expect {
                    source: None,
                    model_id: None,
                },
            )
            .is_err()
                || r.common.episode != ep.episode
            {
                continue;
            }
            world.step = r.common.step;
            let draw = Draw {
                attempt: r.common.attempt,
                fresh_observation: true,
                sampling: r.sampling == u32::from(Sampling::Sample),
                sampling_seed: r.seed,
            };
            publish_step(ports, &gen.step(&ep, &world, draw, observed_ns))?;
            answered += 1;
        }
        if a.episodes > 0 && ep.episode >= a.episodes {
            break;
        }
    }
    emit(&json!({"event": "summary", "answered": answered}));
    Ok(())
}
