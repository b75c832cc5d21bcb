//! The monitor over the simulator's episodes, in-process and on a manual clock: the frames
//! `vigil sim` would publish for a seed (greedy first attempts, the live order: `context`, then
//! per step `robot_state`, `hidden`, `k_vis`, `q_act`, `action`), fed straight to a
//! [`Monitor`]. Calibration, evaluation and benchmarks use it; the result of a step is the one
//! the live sidecar gives for the same frames.

use std::sync::Arc;

use crate::clock::{Clock, ManualClock};
use crate::sidecar::monitor::{Frame, Monitor, ResultSink};
use crate::sim::signals::{Draw, Generator, StepFrames};
use crate::sim::world::{advance, success, Episode, World};

/// How one episode went.
#[derive(Clone, Debug)]
pub struct EpisodeRun {
    pub episode: Episode,
    pub steps: u64,
    pub success: bool,
}

/// Feeds episodes of one seed to a monitor.
pub struct InProcessRun<'g> {
    pub gen: &'g Generator,
    pub seed: u64,
    pub clock: Arc<ManualClock>,
    frames: StepFrames,
}

/// Capture time of `step` of episode `e`: episodes 100 s apart, steps one control period.
pub fn capture_ns(gen: &Generator, e: u64, step: u64) -> u64 {
    1_000_000_000 + e * 100_000_000_000 + step * gen.profile.control_period_ns
}

impl<'g> InProcessRun<'g> {
    pub fn new(gen: &'g Generator, seed: u64) -> InProcessRun<'g> {
        InProcessRun {
            gen,
            seed,
            clock: Arc::new(ManualClock::new(capture_ns(gen, 0, 0))),
            frames: StepFrames::default(),
        }
    }

    /// Runs episode `e` through `monitor`, results to `sink`.
    pub fn episode<C: Clock>(
        &mut self,
        monitor: &mut Monitor<C>,
        e: u64,
        sink: &mut dyn ResultSink,
    ) -> EpisodeRun {
        let gen = self.gen;
        let ep = Episode::draw(self.seed, e, false, &gen.difficulty, &gen.violations);
        let t = capture_ns(gen, e, 0);
        self.clock.set(t);
        let ctx = gen.context(&ep, t);
        monitor.frame(Frame::Context(&ctx, &[]), sink);
        let mut w = World::start(&ep);
        while !w.done(&ep) {
            let t = capture_ns(gen, e, w.step);
            self.clock.set(t);
            let r = gen.robot_state(&w, t);
            monitor.frame(Frame::RobotState(&r, &[]), sink);
            gen.step_into(&ep, &w, Draw::FIRST, t, &mut self.frames);
            let f = &self.frames;
            for (h, p) in &f.hidden {
                monitor.frame(Frame::Hidden(h, p), sink);
            }
            for (h, p) in &f.k_vis {
                monitor.frame(Frame::KVis(h, p), sink);
            }
            for (h, p) in &f.q_act {
                monitor.frame(Frame::QAct(h, p), sink);
            }
            let (h, p) = &f.action;
            monitor.frame(Frame::Action(h, p), sink);
            advance(&ep, &mut w, &self.frames.moves, &gen.difficulty);
        }
        // Anything still open (a frame the monitor refused) is published with what it has.
        self.clock.advance(1_000_000_000);
        monitor.poll(sink);
        EpisodeRun {
            success: success(&ep, &w),
            steps: w.step,
            episode: ep,
        }
    }
}
