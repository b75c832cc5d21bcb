//! A step's state, shared by the router's shell (`machine.rs`: the `Router` value, dispatch,
//! deadlines), its stages (`stages.rs`, `arrival.rs`, `fallback.rs`: judging attempts) and its
//! endings (`ending.rs`): the step in progress, its pending attempt and judged chunks, how it
//! can end early, and what a command says. Types only, and the few functions on them, so the
//! behaviour modules depend on this one and on the shell, never on each other's internals.

use ipc_schemas::{CommandHeader, Common, Source, Stage, StageOutcome};

use super::cost::{StageUse, FALLBACK, REPEAT, STRONG};
use super::decisions::Trail;
use super::purify::Shape;
use super::store::Identity;
use super::verdict::Judgement;

/// A chunk that arrived for the pending attempt (its raw values are in `bufs.raw`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct ChunkMeta {
    pub id: Identity,
    pub digest: u64,
    pub shape: Shape,
    pub period_ns: u64,
    pub t_capture_ns: u64,
    pub action_space: u32,
}

/// The attempt a step is waiting for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Pending {
    pub id: Identity,
    /// When the attempt began: its observation's capture (attempt 0) or its `rerun` request.
    pub not_before_ns: u64,
    pub chunk: Option<ChunkMeta>,
    /// Reasons its action frame was rejected.
    pub frame_reasons: u32,
    /// Reasons its monitor result was rejected.
    pub monitor_reasons: u32,
}

/// The last judged attempt whose chunk decoded (its values are in `bufs.last`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Judged {
    pub meta: ChunkMeta,
    pub judgement: Judgement,
    pub p_hat: Option<[f32; 3]>,
    /// A result of this attempt's identity and digest judged it in time (the fallback acts
    /// only on such a judgement).
    pub monitored: bool,
    /// That result's attention lift, when its attention score was valid.
    pub lift: Option<f32>,
}

/// One step in progress.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct StepState {
    pub episode: u64,
    pub step: u64,
    pub t_capture_ns: u64,
    pub digest: u64,
    pub started_ns: u64,
    pub deadline_ns: u64,
    pub stage: Stage,
    pub stage_started_ns: u64,
    pub stage_deadline_ns: u64,
    pub pending: Option<Pending>,
    pub reruns: u32,
    pub trail: Trail,
    pub first: Option<Judgement>,
    pub last: Option<Judged>,
    pub shadow: bool,
    pub shadow_commanded: bool,
    pub uses: [StageUse; 3],
    pub check_ns: u64,
    /// Capture to the first chunk's arrival: the base VLA's forward pass on this step.
    pub forward_ns: u64,
    /// The router's own reasons (deadline missed).
    pub reasons: u32,
    /// A valid result for this step (any attempt, source or digest) raised the SAFE alarm.
    pub alarm: bool,
}

pub(super) fn stage_index(stage: Stage) -> Option<usize> {
    match stage {
        Stage::Repeat => Some(REPEAT),
        Stage::Fallback => Some(FALLBACK),
        Stage::Strong => Some(STRONG),
        _ => None,
    }
}

/// Ends the step's current stage in the trail and in its cost record.
pub(super) fn close(st: &mut StepState, outcome: StageOutcome, now: u64) {
    let elapsed = now.saturating_sub(st.stage_started_ns);
    st.trail.push(st.stage, outcome, elapsed);
    if let Some(i) = stage_index(st.stage) {
        st.uses[i].elapsed_ns += elapsed;
        st.uses[i].resolved |= outcome == StageOutcome::Resolved;
    }
}

/// Why a step ends before a stage resolved it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum EarlyEnd {
    /// Its deadline passed.
    OutOfTime,
    /// The next step began (counted as out of time as well).
    Superseded,
    /// Its episode ended, or another started.
    EpisodeOver,
}

/// What a command says besides its chunk.
///
/// `chunk_digest` is the digest of the model chunk the command came from, and `purified` says
/// whether and how it changed: the chunk approved as it is (`purified` 0); slowed down
/// (`speed_scaled`), repaired (`suppressed`), or replaced by the fallback's move toward the p̂
/// that chunk's judgement gave (`suppressed`) — always the digest of the judged chunk, so a
/// log joins every command to the chunk and monitor result behind it. A safe-stop hold comes
/// from no chunk: digest 0, `suppressed`, stage `refuse`. The step's decision carries the
/// same digest.
pub(super) struct CommandSpec {
    pub produced_by: Source,
    pub episode: u64,
    pub step: u64,
    pub attempt: u32,
    pub t_capture_ns: u64,
    pub digest: u64,
    pub shape: Shape,
    pub period_ns: u64,
    pub stage: Stage,
    pub purified: u32,
    pub valid_until_ns: u64,
    /// `CommandFlags` bits.
    pub flags: u32,
}

impl CommandSpec {
    /// A command for the chunk `meta` describes, as the model sent it.
    pub fn of(meta: &ChunkMeta, produced_by: Source, stage: Stage, valid_until_ns: u64) -> Self {
        CommandSpec {
            produced_by,
            episode: meta.id.episode,
            step: meta.id.step,
            attempt: meta.id.attempt,
            t_capture_ns: meta.t_capture_ns,
            digest: meta.digest,
            shape: meta.shape,
            period_ns: meta.period_ns,
            stage,
            purified: 0,
            valid_until_ns,
            flags: 0,
        }
    }

    /// The command's header; `payload_len` states the chunk's H × d_a f32 bytes, so the
    /// header describes its payload before any port stamps it.
    pub fn header(&self, now: u64) -> CommandHeader {
        let mut common = Common::new(self.produced_by, self.episode, self.step, self.attempt);
        common.t_capture_ns = self.t_capture_ns;
        common.t_publish_ns = now;
        common.payload_len = (self.shape.rows * self.shape.dim * 4) as u64;
        CommandHeader {
            common,
            chunk_digest: self.digest,
            valid_until_ns: self.valid_until_ns,
            chunk_len: self.shape.rows as u32,
            action_dim: self.shape.dim as u32,
            exec_horizon: self.shape.exec as u32,
            stage: self.stage.into(),
            produced_by: self.produced_by.into(),
            purified: self.purified,
            control_period_ns: self.period_ns,
            flags: self.flags,
            reserved: 0,
        }
    }
}
