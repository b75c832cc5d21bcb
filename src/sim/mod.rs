//! The simulated VLA, robot and operator (docs/SIMULATOR.md): vigil's test bench, since the real
//! policy cannot run here.
//!
//! This module is the pure generator — no iceoryx2 inside — so tests, training data and
//! benchmarks produce frames in-process; `vigil sim` is a thin publisher around it. Data flows
//! [`world::Episode::draw`] (scene, task, failure mode) → [`world::World`] (tool, gripper,
//! objects, phase) → [`world::intent`] (belief, action goal, attended object) →
//! [`signals::Generator::step`] (hidden states, keys and queries, the action chunk, ground
//! truth) → [`world::advance`] (the robot executes the chunk's executed rows). The default
//! difficulty is frozen in [`difficulty`]; shapes are in [`profile`]; [`offline`] writes
//! episodes straight into a log.

pub mod attention;
pub mod controller;
pub mod difficulty;
mod hidden;
pub mod offline;
pub mod profile;
pub mod robot;
pub mod signals;
pub mod world;

pub(crate) use crate::kernels::geometry::add;
use crate::kernels::geometry::{norm, sub};

pub(crate) fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    norm(sub(a, b))
}

/// Runs one episode in-process, greedy first attempts only: `f` sees the world before each
/// step and that step's frames. Returns the final world.
pub fn run_episode(
    gen: &signals::Generator,
    ep: &world::Episode,
    mut f: impl FnMut(&world::World, &signals::StepFrames),
) -> world::World {
    let mut w = world::World::start(ep);
    while !w.done(ep) {
        let frames = gen.step(
            ep,
            &w,
            signals::Draw::FIRST,
            w.step * gen.profile.control_period_ns,
        );
        f(&w, &frames);
        world::advance(ep, &mut w, &frames.moves, &gen.difficulty);
    }
    w
}
