//! The router's core (docs/ROUTER.md): Post-processing Trigger-based Purification as a pure state
//! machine with an injected clock. No iceoryx2, no process, no threads: `vigil router` wraps
//! it, feeding it frames and ticks and publishing what it emits.
//!
//! Data flow. Inputs ([`Input`]) are frames — `action` chunks (base VLA and stronger model),
//! `monitor` results, `context` (the decoding block and object boxes), `robot_state`,
//! `episode`, `operator` — plus ground-truth labels for the cost account, the sidecar's death,
//! and ticks; time comes from the [`Clock`](crate::clock::Clock) the router was built with.
//! Every frame is validated with the contract's own validators first. Outputs go to a
//! [`CommandSink`]: `command`s (decoded metric chunks with valid-until), `rerun` requests, one
//! [`DecisionRecord`] per step, and [`Alert`]s.
//!
//! A step begins with the base VLA's attempt 0 and goes through stages:
//! 1. check: Language-to-State ([`transitions`]) and the policy check v_t ([`check`]) on the
//!    decoded chunk, combined with the monitor result into the verdict ([`verdict`]). A safe
//!    chunk whose digest the fresh result judged is approved; a chunk whose only fault is a
//!    mild speed violation is slowed down and re-checked ([`purify`]); the SAFE alarm stops
//!    the episode and asks for help; a violation no stage can resolve is refused; anything
//!    else escalates:
//! 2. repeat: `rerun` the step up to N times, each attempt judged like the first;
//! 3. control fallback: a move toward p̂ when only the distance triggered, the nearest
//!    policy-satisfying action for a violation, otherwise a hold — resolved only by a
//!    proposal that passes the policy and is not a hold;
//! 4. stronger model: resolved when its chunk passes the policy (and its own monitors when it
//!    has them);
//! 5. refuse: a latched safe stop with an alert, released only by an operator re-arm.
//!
//! Per-stage and per-step deadlines bound every step; a step out of time ends in a safe stop (a
//! hold command). Shadow mode approves the VLA's chunk unchanged and records what would have
//! happened: the first move (`would_have`) and, for a step it would have sent to the hierarchy, a
//! [`ShadowEstimate`]. Its limit: shadow mode never asks for re-runs or the stronger model, so what
//! they would have answered is unknown (those stages are only marked as ones that would have run);
//! the fallback is estimated on the first attempt, where the enforcing router would run it on the
//! last re-run. Shadow steps run no stage, so they leave the stages' resolution estimates p_i
//! alone. The cost account ([`cost`]) models and measures what purification costs.
//!
//! Two readings of the contract to know: a step-level safe stop and a latched refusal are both
//! decided `refuse` (the contract has one code); the decision's `latched` code (the cause, or
//! `none`), and a trail that ends in the `refuse` stage rather than a timed-out one, tell them
//! apart. A silent sidecar — no result for any attempt of a step — latches `sidecar_dead` like
//! a dead one. The sidecar's SAFE
//! alarm stays latched for its episode, so after a re-arm the next step of that episode stops
//! again: once helped, the operator ends the episode or hands over.
//!
//! Layout, in dependency order: leaves (`transitions`, `episodes`, `config`), the policy check
//! (`check`, `purify`), judgement (`verdict`), what arrived (`store`), the account (`cost`,
//! `record`), a step's state (`step`), the shell (`machine`: the `Router` value, dispatch,
//! deadlines, the latch), then a step's behaviour as `impl Router` blocks that use the shell
//! and `step` but not each other's types: `arrival` (filing frames, starting steps), `stages`
//! (judging attempts, escalating), `fallback`, `ending` (every way a step ends). `live` adapts
//! the core to a process's event loop.

mod arrival;
pub mod check;
pub mod config;
pub mod cost;
pub mod decisions;
mod ending;
pub mod episodes;
mod fallback;
pub mod live;
mod machine;
pub mod purify;
mod stages;
mod step;
pub mod store;
pub mod transitions;
pub mod verdict;

use ipc_schemas::{
    ActionHeader, CommandHeader, ContextHeader, EpisodeHeader, MonitorHeader, OperatorHeader,
    RerunHeader, RobotStateHeader, Source, TruthHeader,
};

pub use config::RouterConfig;
pub use decisions::{Alert, AlertKind, DecisionRecord, LatchCause, ShadowEstimate};
pub use machine::{Expectations, Router, RouterCounts, RouterError};

/// One input to the router.
#[derive(Clone, Copy, Debug)]
pub enum Input<'a> {
    /// An `action` frame and its whole payload; `service` is the source whose service it came
    /// on, which the frame's own source field must match.
    Action {
        service: Source,
        header: &'a ActionHeader,
        payload: &'a [u8],
    },
    Monitor(&'a MonitorHeader),
    Context {
        header: &'a ContextHeader,
        payload: &'a [u8],
    },
    RobotState(&'a RobotStateHeader),
    Episode(&'a EpisodeHeader),
    Operator(&'a OperatorHeader),
    /// Ground truth for the missed-risk rate (see [`risky`]).
    Truth {
        episode: u64,
        step: u64,
        risky: bool,
    },
    /// The sidecar died (iceoryx2 dead-node detection).
    SidecarDead,
    /// Time passed: deadlines are checked.
    Tick,
}

impl Input<'_> {
    /// Whether the input only files state (the robot's pose, a decoding block, ground truth)
    /// and checks no deadline. Such frames are read in batches — a loop that sleeps until a
    /// deadline reads the robot states that came meanwhile on waking — and a step that ran out
    /// during the sleep must be ended with the newest of them: expired at the first, its hold
    /// was planned from the state before the sleep, older than the tolerance, and the router
    /// sent no hold at all. The next tick, or any other input, expires the step.
    pub fn only_files_state(&self) -> bool {
        matches!(
            self,
            Input::RobotState(_) | Input::Context { .. } | Input::Truth { .. }
        )
    }
}

/// Where the router's outputs go.
pub trait CommandSink {
    /// An approved (possibly purified) chunk, or a hold: H × d_a f32 in decoded metric units.
    fn command(&mut self, header: &CommandHeader, chunk: &[f32]);
    fn rerun(&mut self, header: &RerunHeader);
    /// Exactly one per step.
    fn decision(&mut self, record: &DecisionRecord);
    fn alert(&mut self, alert: &Alert);
}

/// Whether the simulator's ground truth calls a step risky: its episode has a failure mode.
pub fn risky(truth: &TruthHeader) -> bool {
    truth.failure_mode != u32::from(ipc_schemas::FailureMode::None)
}
