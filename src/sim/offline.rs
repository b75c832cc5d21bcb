//! Offline generation: the simulator's episodes written straight into a vigil log, at CPU
//! speed, for training and calibration data (`vigil sim --offline`).
//!
//! Data flows: worker threads each run whole episodes through the same
//! [`Generator::step_into`] and the same frame order as the live `vigil sim` (episode start,
//! `context`, then per step `robot_state`, `hidden`, `k_vis`, `q_act`, `action`, `truth`, and
//! the episode end) into per-episode lists of [`Frame`]s → the caller's thread hands them on in
//! episode order ([`generate`]) → the recorder pipeline of `vigil record` (validation, tensor
//! policy, codec, writer) with a frame clock, so nothing is dropped and the same arguments give
//! the same file byte for byte, whatever the number of workers.
//!
//! Time is virtual: step k of episode e is stamped (t_capture, t_publish and log time)
//! `t0 + (e · slot + k) · period`, with `slot` = the longest episode + 2 steps, so episodes can
//! be generated in any order and still get the times they would have had one after another.

use std::sync::mpsc;

use ipc_schemas::{service_name, Signal, SignalHeader, Source};

use super::robot::episode_frame;
use super::signals::{Draw, Generator, StepFrames};
use super::world::{advance, success, Episode, World};
use crate::logfile::recorder::ServiceDesc;

/// Virtual time of the first episode's start, ns (a monotonic clock is never 0).
pub const T0_NS: u64 = 1_000_000_000;

/// Frame bytes a worker may hold ahead of the sink.
pub const AHEAD_BYTES: usize = 512 << 20;

/// Steps a worker may run ahead: one episode, or what fits in [`AHEAD_BYTES`].
fn ahead_steps(gen: &Generator, timing: &Timing) -> usize {
    let p = &gen.profile;
    let attention = if gen.publishes_attention() {
        p.attention_layers.len() * (gen.max_payload(Signal::KVis) + gen.max_payload(Signal::QAct))
    } else {
        0
    };
    let step = p.hidden_layers.len() * gen.max_payload(Signal::Hidden)
        + attention
        + gen.max_payload(Signal::Action)
        + 4096;
    (AHEAD_BYTES / step).clamp(2, timing.slot as usize + 1)
}

/// Why offline generation could not run.
#[derive(Debug, thiserror::Error)]
pub enum OfflineError {
    #[error("service name: {0}")]
    Name(String),
    #[error("the period must be at least 1 ns")]
    Period,
    #[error("cannot start a worker thread")]
    Thread(#[source] std::io::Error),
    #[error("a worker thread panicked")]
    Panicked,
    #[error("the sink refused a frame: {0}")]
    Sink(String),
}

/// The services the live sim publishes for a generator, in the order frames are offered, and
/// the index of each.
#[derive(Clone, Debug)]
pub struct Services {
    pub descs: Vec<ServiceDesc>,
    hidden: Vec<usize>,
    k_vis: Vec<usize>,
    q_act: Vec<usize>,
    action: usize,
    truth: usize,
    context: usize,
    robot_state: usize,
    episode: usize,
}

impl Services {
    /// The services of `gen` under `<prefix>/<robot>`.
    pub fn new(prefix: &str, robot: &str, gen: &Generator) -> Result<Services, OfflineError> {
        let mut descs = Vec::new();
        let mut add = |signal: Signal, source: Option<Source>, layer: Option<u32>| {
            let name = service_name(prefix, robot, source, signal, layer)
                .map_err(|e| OfflineError::Name(e.to_string()))?;
            descs.push(ServiceDesc {
                name,
                signal,
                source,
                layer,
            });
            Ok::<usize, OfflineError>(descs.len() - 1)
        };
        let src = Some(gen.source());
        let p = &gen.profile;
        let hidden = p
            .hidden_layers
            .iter()
            .map(|&l| add(Signal::Hidden, src, Some(l)))
            .collect::<Result<_, _>>()?;
        let tensors = gen.publishes_attention();
        let layers: &[u32] = if tensors { &p.attention_layers } else { &[] };
        let k_vis = layers
            .iter()
            .map(|&l| add(Signal::KVis, src, Some(l)))
            .collect::<Result<_, _>>()?;
        let q_act = layers
            .iter()
            .map(|&l| add(Signal::QAct, src, Some(l)))
            .collect::<Result<_, _>>()?;
        let action = add(Signal::Action, src, None)?;
        let truth = add(Signal::Truth, src, None)?;
        let context = add(Signal::Context, src, None)?;
        let robot_state = add(Signal::RobotState, None, None)?;
        let episode = add(Signal::Episode, None, None)?;
        Ok(Services {
            descs,
            hidden,
            k_vis,
            q_act,
            action,
            truth,
            context,
            robot_state,
            episode,
        })
    }
}

/// One frame as a publisher would send it: the header's bytes with `payload_len` and
/// `t_publish_ns` stamped, and the payload.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Frame {
    pub service: usize,
    /// Virtual receive time (the log time).
    pub t_ns: u64,
    pub header: Vec<u8>,
    pub payload: Vec<u8>,
}

/// How one episode ended.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EpisodeEnd {
    pub episode: u64,
    pub steps: u64,
    pub success: bool,
}

/// What [`generate`] hands on, in order: each step's frames (the episode's start frames with
/// its first step), then the episode's end.
#[derive(Debug)]
pub enum Event {
    Frames(Vec<Frame>),
    End(EpisodeEnd),
}

/// The virtual clock of a run.
#[derive(Clone, Copy, Debug)]
pub struct Timing {
    pub period_ns: u64,
    /// Steps between two episodes' starts.
    pub slot: u64,
}

impl Timing {
    pub fn new(gen: &Generator, period_ns: u64) -> Result<Timing, OfflineError> {
        if period_ns == 0 {
            return Err(OfflineError::Period);
        }
        Ok(Timing {
            period_ns,
            slot: gen.difficulty.max_steps + 2,
        })
    }

    /// Time of step `k` of episode `e` (k = 0 is the episode's start, its first step too).
    pub fn at(&self, e: u64, k: u64) -> u64 {
        T0_NS.saturating_add(
            e.saturating_mul(self.slot)
                .saturating_add(k)
                .saturating_mul(self.period_ns),
        )
    }
}

fn push<H: SignalHeader>(out: &mut Vec<Frame>, service: usize, t: u64, h: &H, payload: &[u8]) {
    let mut h = *h;
    let c = h.common_mut();
    c.payload_len = payload.len() as u64;
    c.t_publish_ns = t;
    out.push(Frame {
        service,
        t_ns: t,
        header: bytemuck::bytes_of(&h).to_vec(),
        payload: payload.to_vec(),
    });
}

/// Runs episode `e` of `seed` as the live sim does (greedy first attempts, no re-runs),
/// handing `out` the frames in publishing order, one step at a time; stops early when `out`
/// returns false.
pub fn run_episode(
    gen: &Generator,
    services: &Services,
    seed: u64,
    e: u64,
    timing: &Timing,
    frames: &mut StepFrames,
    out: &mut dyn FnMut(Event) -> bool,
) {
    let ep = Episode::draw(seed, e, false, &gen.difficulty, &gen.violations);
    let mut world = World::start(&ep);
    let mut batch = Vec::new();
    let t = timing.at(e, 0);
    push(
        &mut batch,
        services.episode,
        t,
        &episode_frame(&ep, None, t),
        &[],
    );
    push(&mut batch, services.context, t, &gen.context(&ep, t), &[]);
    while !world.done(&ep) {
        let t = timing.at(e, world.step);
        push(
            &mut batch,
            services.robot_state,
            t,
            &gen.robot_state(&world, t),
            &[],
        );
        gen.step_into(&ep, &world, Draw::FIRST, t, frames);
        for (&s, (h, p)) in services.hidden.iter().zip(&frames.hidden) {
            push(&mut batch, s, t, h, p);
        }
        for (&s, (h, p)) in services.k_vis.iter().zip(&frames.k_vis) {
            push(&mut batch, s, t, h, p);
        }
        for (&s, (h, p)) in services.q_act.iter().zip(&frames.q_act) {
            push(&mut batch, s, t, h, p);
        }
        push(
            &mut batch,
            services.action,
            t,
            &frames.action.0,
            &frames.action.1,
        );
        push(&mut batch, services.truth, t, &frames.truth, &[]);
        if !out(Event::Frames(core::mem::take(&mut batch))) {
            return;
        }
        advance(&ep, &mut world, &frames.moves, &gen.difficulty);
    }
    let ok = success(&ep, &world);
    let t = timing.at(e, world.step);
    push(
        &mut batch,
        services.episode,
        t,
        &episode_frame(&ep, Some(ok), t),
        &[],
    );
    if out(Event::Frames(batch)) {
        out(Event::End(EpisodeEnd {
            episode: e,
            steps: world.step,
            success: ok,
        }));
    }
}

/// Runs episodes `0..episodes` of `seed` on `jobs` worker threads and hands their events to
/// `sink` in episode order. Worker i runs episodes i, i + jobs, … and streams each step into a
/// channel of its own, which the sink's thread reads in turn, so the order is fixed. A channel
/// holds up to one episode's worth of steps (`timing.slot`), fewer when that would exceed
/// [`AHEAD_BYTES`] of frames, so a worker can run well ahead while the sink takes another
/// worker's episode and memory stays below `jobs` × [`AHEAD_BYTES`]. A sink error stops the
/// run.
pub fn generate(
    gen: &Generator,
    services: &Services,
    (seed, episodes): (u64, u64),
    timing: &Timing,
    jobs: usize,
    sink: &mut dyn FnMut(Event) -> Result<(), String>,
) -> Result<(), OfflineError> {
    let jobs = jobs.clamp(1, episodes.clamp(1, 1024) as usize);
    std::thread::scope(|scope| {
        let mut workers = Vec::with_capacity(jobs);
        let mut channels = Vec::with_capacity(jobs);
        for i in 0..jobs {
            let (tx, rx) = mpsc::sync_channel::<Event>(ahead_steps(gen, timing));
            channels.push(rx);
            let worker = std::thread::Builder::new()
                .name(format!("vigil-sim-offline-{i}"))
                .spawn_scoped(scope, move || {
                    let mut frames = StepFrames::default();
                    let mut e = i as u64;
                    let mut open = true;
                    while open && e < episodes {
                        let mut send = |ev: Event| {
                            open = tx.send(ev).is_ok();
                            open
                        };
                        run_episode(gen, services, seed, e, timing, &mut frames, &mut send);
                        e += jobs as u64;
                    }
                })
                .map_err(OfflineError::Thread)?;
            workers.push(worker);
        }
        let mut result = Ok(());
        'episodes: for e in 0..episodes {
            let rx = &channels[(e % jobs as u64) as usize];
            loop {
                let Ok(ev) = rx.recv() else {
                    // The worker died before finishing its episode.
                    result = Err(OfflineError::Panicked);
                    break 'episodes;
                };
                let end = matches!(ev, Event::End(_));
                if let Err(why) = sink(ev) {
                    result = Err(OfflineError::Sink(why));
                    break 'episodes;
                }
                if end {
                    break;
                }
            }
        }
        // Closing the channels stops workers still running.
        drop(channels);
        let mut panicked = false;
        for w in workers {
            panicked |= w.join().is_err();
        }
        match result {
            Ok(()) if panicked => Err(OfflineError::Panicked),
            r => r,
        }
    })
}
