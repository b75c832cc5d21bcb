//! The state machine's shell: the [`Router`] value, its start-up, the dispatch of each input
//! (validated first), deadlines, latching and releasing the stop, and safe-stop commands.
//! The life of one step — judging attempts, stages, approval — is in `stages.rs`.
//!
//! Data flow: `handle(input)` reads the clock once, expires every deadline that has passed
//! (so a frame that arrives late is seen after its deadline fired, never before), then files
//! or acts on the input. All buffers are allocated in [`Router::new`].

use std::sync::Arc;

use serde::Serialize;

use ipc_schemas::validate::{
    validate_context, validate_episode, validate_monitor, validate_operator, validate_robot_state,
};
use ipc_schemas::{
    CommandFlags, EpisodeEvent, EpisodeHeader, Expect, Limits, OperatorCommand, Purified, Source,
    Stage, MAX_ACTION_DIM,
};

use super::check::PolicyChecker;
use super::config::{ConfigError, RouterConfig};
use super::cost::{CostAccount, CostReport};
use super::decisions::{Alert, AlertKind, LatchCause};
use super::episodes::EpisodeInfo;
use super::purify::{hold, Scene, Shape};
use super::step::{CommandSpec, EarlyEnd, StepState};
use super::store::Store;
use super::transitions::Transition;
use super::{CommandSink, Input};
use crate::clock::Clock;
use crate::policy::Policy;

/// What frames must match beyond the contract's own checks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Expectations {
    /// `model_id` of the base VLA's frames; `None` accepts any.
    pub base_model_id: Option<u64>,
    /// `model_id` of the stronger model's frames.
    pub strong_model_id: Option<u64>,
    /// `thresholds_version` monitor results must carry.
    pub thresholds_version: Option<u64>,
}

/// Event counters, for `stats` and the exit summary.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct RouterCounts {
    /// Frames that failed validation.
    pub rejected: u64,
    /// Valid frames that belong to no step in progress (late, duplicate, unrequested).
    pub ignored: u64,
    pub steps: u64,
    /// Valid first chunks (base, attempt 0) that began no step: their episode is not the one
    /// the operator started, or their step is not after the last one begun in it.
    pub not_started: u64,
    /// Steps ended because the next step began.
    pub superseded: u64,
    /// Steps ended because their episode ended or another started.
    pub episode_ended: u64,
    /// Steps that ran out of time (superseded ones included).
    pub step_timeouts: u64,
    pub stage_timeouts: u64,
    pub reruns: u64,
    pub commands: u64,
    /// Safe stops (holds) commanded.
    pub holds: u64,
    /// Safe stops that could not be commanded (no decoding block, no robot state within
    /// tolerance of now, or a joint-space decoding block, which has no hold the router can
    /// compute).
    pub holds_unavailable: u64,
    pub latches: u64,
}

/// Why a router could not be built.
#[derive(Debug, thiserror::Error)]
pub enum RouterError {
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// Preallocated working memory.
pub(super) struct Buffers {
    /// The pending attempt's raw (normalised) chunk.
    pub raw: Vec<f32>,
    /// The chunk being judged or proposed, decoded.
    pub work: Vec<f32>,
    /// The last judged attempt's decoded chunk (what the fallback repairs).
    pub last: Vec<f32>,
    pub trans: Vec<Transition>,
}

/// The router core.
pub struct Router {
    pub(super) cfg: RouterConfig,
    pub(super) checker: PolicyChecker,
    clock: Arc<dyn Clock>,
    pub(super) expect: Expectations,
    pub(super) limits: Limits,
    pub(super) store: Store,
    pub(super) step: Option<StepState>,
    pub(super) last_started: Option<(u64, u64)>,
    pub(super) latch: Option<LatchCause>,
    /// Since when the sidecar is known dead. A re-arm releases the stop, not this: it clears
    /// only when a result judges an attempt that began after the death, and while it is set
    /// nothing is approved.
    pub(super) sidecar_dead_since: Option<u64>,
    /// The step (episode, step) of the latest valid base result: the sidecar spoke about it.
    /// A stage that needs no result of its own (an unmonitored stronger model) approves only
    /// in a step the sidecar spoke about; a silent sidecar approves nothing.
    pub(super) heard: Option<(u64, u64)>,
    pub(super) shadow: bool,
    pub(super) cost: CostAccount,
    pub(super) bufs: Buffers,
    pub(super) counters: RouterCounts,
    /// Shape and row period of the last chunk seen, for the shape of hold commands.
    pub(super) last_shape: Option<(Shape, u64)>,
}

impl Router {
    pub fn new(
        cfg: RouterConfig,
        policy: &Policy,
        clock: Arc<dyn Clock>,
        expect: Expectations,
    ) -> Result<Router, RouterError> {
        cfg.check()?;
        let cap = cfg.max_chunk_len as usize * MAX_ACTION_DIM;
        let limits = Limits {
            max_chunk: cfg.max_chunk_len,
            ..Limits::default()
        };
        let d = &cfg.deadlines;
        let store = Store::new(d.robot_state_tolerance_ns);
        Ok(Router {
            checker: PolicyChecker::new(policy, &cfg.purify),
            cost: CostAccount::new(&cfg.cost, &cfg.hierarchy),
            shadow: cfg.shadow,
            cfg,
            clock,
            expect,
            limits,
            store,
            step: None,
            last_started: None,
            latch: None,
            sidecar_dead_since: None,
            heard: None,
            bufs: Buffers {
                raw: vec![0.0; cap],
                work: vec![0.0; cap],
                last: vec![0.0; cap],
                trans: vec![Transition::ZERO; cap / MAX_ACTION_DIM],
            },
            counters: RouterCounts::default(),
            last_shape: None,
        })
    }

    /// Feeds one input; outputs go to `sink`.
    pub fn handle(&mut self, input: Input<'_>, sink: &mut dyn CommandSink) {
        let now = self.clock.now_ns();
        if !input.only_files_state() {
            self.expire(now, sink);
        }
        let any = Expect {
            source: None,
            model_id: None,
        };
        match input {
            Input::Action {
                service,
                header,
                payload,
            } => self.on_action(now, service, header, payload, sink),
            Input::Monitor(h) => match validate_monitor(h, &[], &any) {
                Ok(()) => self.on_monitor(now, h, 0, sink),
                Err(e) => {
                    self.counters.rejected += 1;
                    self.on_monitor(now, h, e.reason(), sink);
                }
            },
            Input::Context { header, payload } => {
                match validate_context(header, payload, &self.limits, &any) {
                    Ok(_) => self.store.put_context(header),
                    Err(_) => self.counters.rejected += 1,
                }
            }
            Input::RobotState(h) => {
                let filed =
                    validate_robot_state(h, &[], &any).is_ok() && self.store.put_robot(h, now);
                if !filed {
                    self.counters.rejected += 1;
                }
            }
            Input::Episode(h) => match validate_episode(h, &[], &any) {
                Ok(()) => self.on_episode(now, h, sink),
                Err(_) => self.counters.rejected += 1,
            },
            Input::Operator(h) => match validate_operator(h, &[], &any) {
                Ok(()) => self.on_operator(now, h.command, sink),
                Err(_) => self.counters.rejected += 1,
            },
            Input::Truth {
                episode,
                step,
                risky,
            } => self.cost.truth(episode, step, risky),
            Input::SidecarDead => {
                self.sidecar_dead_since.get_or_insert(now);
                self.latch_or_record(now, LatchCause::SidecarDead, sink);
            }
            Input::Tick => {}
        }
    }

    /// When the router next needs a [`Input::Tick`], CLOCK_MONOTONIC ns.
    pub fn next_deadline_ns(&self) -> Option<u64> {
        self.step
            .as_ref()
            .map(|s| s.stage_deadline_ns.min(s.deadline_ns))
    }

    pub fn latched(&self) -> Option<LatchCause> {
        self.latch
    }

    /// Whether the sidecar was reported dead and has not been seen alive since.
    pub fn sidecar_dead(&self) -> bool {
        self.sidecar_dead_since.is_some()
    }

    pub fn shadow(&self) -> bool {
        self.shadow
    }

    pub fn counters(&self) -> RouterCounts {
        self.counters
    }

    /// The cost account as JSON-ready values.
    pub fn report(&self) -> CostReport {
        self.cost.report()
    }

    pub fn config(&self) -> &RouterConfig {
        &self.cfg
    }

    fn expire(&mut self, now: u64, sink: &mut dyn CommandSink) {
        while let Some(st) = &self.step {
            // The step's deadline first: after a late tick, a stage that ran out and the step
            // that ran out are both past, and starting the next stage then would only ask for
            // answers nobody can wait for.
            if now >= st.deadline_ns {
                if self.heard != Some((st.episode, st.step)) && !st.shadow {
                    // Not one result for any attempt of the step: the sidecar is silent.
                    self.latch(now, LatchCause::SidecarDead, sink);
                } else {
                    self.end_early(now, EarlyEnd::OutOfTime, sink);
                }
            } else if now >= st.stage_deadline_ns {
                self.counters.stage_timeouts += 1;
                self.stage_out_of_time(now, sink);
            } else {
                return;
            }
        }
    }

    /// A start makes its episode the only one whose steps may begin; an end closes it. Either
    /// ends a step in progress: its instruction is gone or no longer the operator's.
    fn on_episode(&mut self, now: u64, h: &EpisodeHeader, sink: &mut dyn CommandSink) {
        let episode = h.common.episode;
        if h.event == u32::from(EpisodeEvent::Start) {
            if self.step.is_some() {
                self.end_early(now, EarlyEnd::EpisodeOver, sink);
            }
            self.store.episodes.start(EpisodeInfo {
                episode,
                instruction_id: h.instruction_id,
            });
        } else if self.store.episodes.end(episode)
            && self.step.as_ref().is_some_and(|s| s.episode == episode)
        {
            self.end_early(now, EarlyEnd::EpisodeOver, sink);
        }
    }

    fn on_operator(&mut self, now: u64, command: u32, sink: &mut dyn CommandSink) {
        match OperatorCommand::try_from(command) {
            Ok(OperatorCommand::Rearm) => {
                if self.latch.take().is_some() {
                    self.alert(now, AlertKind::Rearmed, sink);
                }
            }
            Ok(OperatorCommand::Stop) => self.latch(now, LatchCause::Operator, sink),
            Ok(OperatorCommand::ShadowOn) => self.shadow = true,
            Ok(OperatorCommand::ShadowOff) => self.shadow = false,
            Err(_) => self.counters.rejected += 1,
        }
    }

    pub(super) fn alert(&self, now: u64, kind: AlertKind, sink: &mut dyn CommandSink) {
        sink.alert(&Alert {
            kind,
            episode: self.step.as_ref().map(|s| s.episode),
            step: self.step.as_ref().map(|s| s.step),
            t_ns: now,
        });
    }

    /// Shadow mode only records what a stop it did not make would have been; the operator's
    /// own stop is always obeyed.
    pub(super) fn latch_or_record(
        &mut self,
        now: u64,
        cause: LatchCause,
        sink: &mut dyn CommandSink,
    ) {
        if self.shadow && cause != LatchCause::Operator {
            self.alert(now, AlertKind::WouldHaveStopped(cause), sink);
        } else {
            self.latch(now, cause, sink);
        }
    }

    /// Latches a safe stop: one hold command, an alert, and the step in progress refused.
    /// Nothing is commanded again until an operator re-arms.
    pub(super) fn latch(&mut self, now: u64, cause: LatchCause, sink: &mut dyn CommandSink) {
        if self.latch.is_some() {
            return;
        }
        self.counters.latches += 1;
        let commanded = self.command_hold(now, sink);
        self.latch = Some(cause);
        self.alert(now, AlertKind::LatchedStop(cause), sink);
        if self.step.is_some() {
            self.finish_refused(now, cause, commanded, sink);
        }
    }

    /// Commands a hold where the tool is now; false when the router cannot (no decoding block,
    /// or no robot state recent enough to say where the tool and gripper are: a hold at a stale
    /// pose would move back, or open a closed gripper), leaving the controller's watchdog to
    /// stop at valid-until.
    pub(super) fn command_hold(&mut self, now: u64, sink: &mut dyn CommandSink) -> bool {
        let (episode, step) = match (&self.step, self.last_started) {
            (Some(s), _) => (s.episode, s.step),
            (None, Some(l)) => l,
            (None, None) => (0, 0),
        };
        let Some(ctx) = self
            .store
            .context(Source::Base, episode)
            .or_else(|| self.store.any_context(Source::Base))
        else {
            self.counters.holds_unavailable += 1;
            return false;
        };
        let Some(robot) = self.store.current_robot(now) else {
            self.counters.holds_unavailable += 1;
            return false;
        };
        let dec = &ctx.decoding;
        let dim = dec.action_dim as usize;
        let (shape, period) = match self.last_shape {
            Some((s, p)) if s.dim == dim => (s, p),
            _ => (
                Shape {
                    rows: 1,
                    exec: 1,
                    dim,
                },
                self.cfg.deadlines.hold_valid_ns,
            ),
        };
        let scene = Scene {
            checker: &self.checker,
            dec,
            start: robot.start,
            dt_s: period as f32 * 1e-9,
            instruction: None,
            objects: &[],
        };
        if !hold(&mut self.bufs.work, shape, &scene) {
            self.counters.holds_unavailable += 1;
            return false;
        }
        let header = CommandSpec {
            produced_by: Source::None,
            episode,
            step,
            attempt: 0,
            t_capture_ns: robot.t_ns,
            digest: 0,
            shape,
            period_ns: period,
            stage: Stage::Refuse,
            purified: Purified::SUPPRESSED,
            valid_until_ns: now.saturating_add(self.cfg.deadlines.hold_valid_ns),
            flags: CommandFlags::HOLD | CommandFlags::SAFE_STOP,
        }
        .header(now);
        sink.command(&header, &self.bufs.work[..shape.len()]);
        self.counters.commands += 1;
        self.counters.holds += 1;
        true
    }
}
