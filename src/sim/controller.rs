//! The simulated arm controller of the closed loop: with a router present, the robot executes
//! only `command`s — never the VLA's chunk directly — and holds when there is none for the
//! step or its valid-until has passed. This is the watchdog a real arm controller must have
//! too: a command is executed only before its `valid_until_ns`, and a controller that hears
//! nothing stops.
//!
//! Data flow: the sim offers every `command` frame it receives ([`Controller::offer`]); the
//! latest valid one for the current step is kept (a later one — a re-run's approval, a safe
//! stop — replaces an earlier one). At the end of the step's control period the sim asks for
//! the step's motion ([`Controller::take`]): the command's executed rows as [`Move`]s, or
//! none (a hold). Buffers are preallocated; nothing here allocates per step.

use ipc_schemas::validate::validate_command;
use ipc_schemas::{
    ActionDecoding, CommandFlags, CommandHeader, Dtype, Expect, Limits, Stage, MAX_ACTION_DIM,
};
use serde::Serialize;

use super::world::Move;
use crate::kernels::convert::to_f32;
use crate::kernels::decode::gripper_closes;

/// What the robot did in one step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Executed {
    /// A command's rows, produced by `stage`.
    Command { stage: Stage, hold: bool },
    /// No command arrived for the step: held.
    NoCommand,
    /// The step's command was past its valid-until when the step ended: held.
    Expired,
}

/// Counts over the run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct ControllerCounters {
    /// Steps that executed a command (holds included).
    pub executed: u64,
    /// Of them, hold commands.
    pub hold_commands: u64,
    /// Steps held because no command came.
    pub no_command: u64,
    /// Steps held because the command had expired.
    pub expired: u64,
    /// Commands refused: invalid, or not for the current step.
    pub rejected: u64,
    /// Commands replaced by a later one for the same step.
    pub replaced: u64,
}

/// Keeps the step's command and turns it into motion.
pub struct Controller {
    header: Option<CommandHeader>,
    rows: Vec<f32>,
    limits: Limits,
    pub counters: ControllerCounters,
}

impl Default for Controller {
    fn default() -> Self {
        Controller::new(1024)
    }
}

impl Controller {
    /// Room for chunks of up to `max_rows` rows.
    pub fn new(max_rows: u32) -> Self {
        Controller {
            header: None,
            rows: Vec::with_capacity(max_rows as usize * MAX_ACTION_DIM),
            limits: Limits {
                max_chunk: max_rows,
                ..Limits::default()
            },
            counters: ControllerCounters::default(),
        }
    }

    /// A `command` frame; kept when it is valid and for step `(episode, step)`.
    pub fn offer(&mut self, h: &CommandHeader, payload: &[u8], (episode, step): (u64, u64)) {
        let any = Expect {
            source: None,
            model_id: None,
        };
        let ok = validate_command(h, payload, &self.limits, &any).is_ok()
            && h.common.episode == episode
            && h.common.step == step;
        if !ok {
            self.counters.rejected += 1;
            return;
        }
        if self.header.is_some() {
            self.counters.replaced += 1;
        }
        // Validated: f32 rows of `action_dim`, within `max_chunk` (the capacity reserved at start).
        self.rows.resize(payload.len() / 4, 0.0);
        if to_f32(payload, Dtype::F32, &mut self.rows).is_err() {
            self.counters.rejected += 1;
            return;
        }
        self.header = Some(*h);
    }

    /// The motion of step `(episode, step)` at `now_ns` into `out`, and what it was; the kept
    /// command is used up either way.
    pub fn take(
        &mut self,
        (episode, step): (u64, u64),
        now_ns: u64,
        dec: &ActionDecoding,
        out: &mut Vec<Move>,
    ) -> Executed {
        out.clear();
        let Some(h) = self
            .header
            .take()
            .filter(|h| h.common.episode == episode && h.common.step == step)
        else {
            self.counters.no_command += 1;
            return Executed::NoCommand;
        };
        if now_ns > h.valid_until_ns {
            self.counters.expired += 1;
            return Executed::Expired;
        }
        let d = h.action_dim as usize;
        let t0 = dec.translation_index as usize;
        let dt_s = h.control_period_ns as f32 * 1e-9;
        for row in self.rows.chunks_exact(d).take(h.exec_horizon as usize) {
            let Some(t) = row.get(t0..t0 + 3) else {
                break;
            };
            out.push(Move {
                delta: [t[0], t[1], t[2]],
                close: gripper_closes(row, dec),
                dt_s,
            });
        }
        let hold = h.flags & CommandFlags::HOLD != 0;
        self.counters.executed += 1;
        self.counters.hold_commands += u64::from(hold);
        Executed::Command {
            stage: Stage::try_from(h.stage).unwrap_or(Stage::Refuse),
            hold,
        }
    }
}
