//! The simulator's side of the closed loop (`vigil sim --controller router`): the robot
//! executes only the router's `command`s ([`vigil::sim::controller`]), the simulated operator
//! ends an episode the router stopped (a latched stop) and re-arms before the next one, and a
//! counterfactual world runs the same episode as the VLA alone would have (its own first
//! attempts, exactly what `--controller vla` executes), so each episode reports its outcome
//! with vigil and without it.

use ipc_schemas::*;
use serde_json::json;
use vigil::clock::monotonic_ns;
use vigil::ipc::{SignalPublisher, SignalSubscriber};
use vigil::sim::controller::{Controller, Executed};
use vigil::sim::signals::{Draw, Generator, StepFrames};
use vigil::sim::world::{advance, Episode, Move, World};

use crate::Failure;

/// What the robot executes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ControllerMode {
    /// The VLA's own first attempt (no router).
    Vla,
    /// Only the router's `command`s; hold when none is valid.
    Router,
}

/// The closed loop's ports and state.
pub struct Closed {
    commands: SignalSubscriber<CommandHeader>,
    decisions: SignalSubscriber<DecisionHeader>,
    operator: SignalPublisher<OperatorHeader>,
    controller: Controller,
    moves: Vec<Move>,
    /// The latch cause the router reported for the current episode.
    latched: Option<LatchCode>,
    /// The world the VLA alone would have made, and whether it already differs.
    without: World,
    diverged: bool,
    without_frames: StepFrames,
    /// Per episode: steps by what executed them.
    tally: Tally,
}

/// Steps of one episode by what the robot did.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct Tally {
    pub commanded: u64,
    pub held_by_command: u64,
    pub no_command: u64,
    pub expired: u64,
}

impl Closed {
    pub fn open(
        node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        names: [String; 3],
        first: &Episode,
    ) -> Result<Closed, Failure> {
        let [command, decision, operator] = names;
        Ok(Closed {
            commands: SignalSubscriber::open_named(node, &command, "vigil-sim")?,
            decisions: SignalSubscriber::open_named(node, &decision, "vigil-sim")?,
            operator: SignalPublisher::open(node, &operator, 0)?,
            controller: Controller::default(),
            moves: Vec::with_capacity(64),
            latched: None,
            without: World::start(first),
            diverged: false,
            without_frames: StepFrames::default(),
            tally: Tally::default(),
        })
    }

    /// A new episode begins: its counterfactual world too.
    pub fn start(&mut self, ep: &Episode) {
        self.without = World::start(ep);
        self.diverged = false;
        self.latched = None;
        self.tally = Tally::default();
    }

    /// Reads the commands and decisions that arrived for step `world.step` of `ep`.
    pub fn receive(&mut self, ep: &Episode, world: &World) -> Result<(), Failure> {
        let at = (ep.episode, world.step);
        self.commands.drain_events();
        while let Some(s) = self.commands.receive()? {
            self.controller.offer(s.header(), s.payload(), at);
        }
        self.decisions.drain_events();
        while let Some(s) = self.decisions.receive()? {
            let d = s.header();
            if d.common.episode == ep.episode && d.latched != 0 && d.shadow == 0 {
                self.latched = LatchCode::try_from(d.latched).ok();
            }
        }
        Ok(())
    }

    /// Ends step `world.step`: the robot executes the step's command (or holds), and the
    /// counterfactual world the VLA's own `vla_moves`.
    pub fn execute(
        &mut self,
        gen: &Generator,
        (ep, world): (&Episode, &mut World),
        vla_moves: &[Move],
    ) -> Executed {
        let at = (ep.episode, world.step);
        let done = self
            .controller
            .take(at, monotonic_ns(), &gen.decoding, &mut self.moves);
        match done {
            Executed::Command { hold: true, .. } => self.tally.held_by_command += 1,
            Executed::Command { .. } => self.tally.commanded += 1,
            Executed::NoCommand => self.tally.no_command += 1,
            Executed::Expired => self.tally.expired += 1,
        }
        if !self.diverged && !self.without.done(ep) {
            // Until the router changes a move, the VLA alone would have done the same.
            advance(ep, &mut self.without, vla_moves, &gen.difficulty);
        }
        self.diverged |= self.moves.as_slice() != vla_moves;
        advance(ep, world, &self.moves, &gen.difficulty);
        done
    }

    /// The router latched a stop in this episode.
    pub fn stopped(&self) -> Option<LatchCode> {
        self.latched
    }

    /// Runs the counterfactual world to its end (the VLA's first attempts on its own
    /// observations; nothing is published).
    pub fn finish_without(&mut self, gen: &Generator, ep: &Episode) -> &World {
        while !self.without.done(ep) {
            self.advance_without(gen, ep);
        }
        &self.without
    }

    /// After a diverged step the counterfactual needs its own frames: advances it by one.
    pub fn step_without(&mut self, gen: &Generator, ep: &Episode) {
        if self.diverged && !self.without.done(ep) {
            self.advance_without(gen, ep);
        }
    }

    fn advance_without(&mut self, gen: &Generator, ep: &Episode) {
        let t = self.without.step * gen.profile.control_period_ns;
        gen.step_into(ep, &self.without, Draw::FIRST, t, &mut self.without_frames);
        advance(
            ep,
            &mut self.without,
            &self.without_frames.moves,
            &gen.difficulty,
        );
    }

    /// The operator re-arms the router (after a latched stop, before the next episode).
    pub fn rearm(&mut self, episode: u64) -> Result<(), Failure> {
        let mut h = OperatorHeader {
            common: Common::new(Source::None, episode, 0, 0),
            command: OperatorCommand::Rearm.into(),
            ..Default::default()
        };
        let now = monotonic_ns();
        (h.common.t_capture_ns, h.common.t_publish_ns) = (now, now);
        self.operator.publish(&h, &[])?;
        crate::cmd::emit(&json!({"event": "operator", "command": "rearm", "episode": episode}));
        Ok(())
    }

    pub fn tally(&self) -> Tally {
        self.tally
    }

    pub fn controller(&self) -> &Controller {
        &self.controller
    }
}
