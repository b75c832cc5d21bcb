//! The control fallback (docs/ROUTER.md §3, stage 2): a classical controller whose proposal depends
//! on the trigger of the step's last judged attempt, computed from the pose the robot is in now.
//!
//! - the nearest policy-satisfying action ([`repair`] with every edit allowed) when the only
//!   fault was a policy violation — judged by a fresh result of the chunk's own digest that
//!   found nothing else, under a known, authorised instruction;
//! - a speed-limited move toward the probe's target p̂ when only the distance triggered and the
//!   attention is good: a valid score with a lift of at least `purify.fallback_min_lift`, so
//!   the policy's own intent backs the probe's target;
//! - otherwise a hold, which addresses no trigger.
//!
//! It is resolved only by a proposal that passes the policy and is not a hold; a hold, or a
//! fallback that cannot run (no judged chunk, no recent robot state, a dead sidecar, a stale
//! observation, no scene), escalates. Shadow mode asks for the same proposal to estimate what
//! the fallback would have done, without commanding it.

use ipc_schemas::{Purified, Source, StageOutcome};

use super::machine::Router;
use super::purify::{is_hold, move_toward, repair, Repairs};
use super::stages::scene_for;
use super::step::ChunkMeta;
use super::CommandSink;

impl Router {
    /// The fallback's proposal for the step's last judged attempt, written to `bufs.work`:
    /// Ok((the judged chunk, `Purified` bits)) when it resolves the step, else the stage's
    /// outcome (`Escalated` for a hold, `Failed` when it could not run). Its command carries
    /// the judged chunk's digest either way (see `CommandSpec`).
    pub(super) fn fallback_proposal(&mut self, now: u64) -> Result<(ChunkMeta, u32), StageOutcome> {
        let last = self.step.as_ref().and_then(|s| s.last);
        let (Some(last), Some(start), None) = (last, self.start_now(now), self.sidecar_dead_since)
        else {
            return Err(StageOutcome::Failed);
        };
        let meta = last.meta;
        if self.observation_reasons(now, &meta) != 0 {
            // The judged chunk answers an observation too old (or otherwise unusable) now.
            return Err(StageOutcome::Failed);
        }
        let scene = scene_for(&self.store, &self.checker, &meta, start)
            .map_err(|_| StageOutcome::Failed)?;
        let (shape, len) = (meta.shape, meta.shape.len());
        let (work, trans) = (&mut self.bufs.work[..len], &mut self.bufs.trans);
        let j = last.judgement;
        let good_lift = last
            .lift
            .is_some_and(|l| l >= self.cfg.purify.fallback_min_lift);
        // A repair addresses a violation only; any other fault (no or mismatched result, a
        // missed deadline, low attention, missing input) is left for a later stage.
        let proposal = if last.monitored && j.violation_only() {
            work.copy_from_slice(&self.bufs.last[..len]);
            repair(work, shape, &scene, trans, Repairs::All).ok()
        } else if let (true, true, Some(target)) =
            (last.monitored && good_lift, j.distance_only(), last.p_hat)
        {
            let limit = self.checker.linear_limit(scene.start.position, target);
            let speed =
                self.cfg.purify.fallback_speed_m_s.min(limit) * self.cfg.purify.speed_margin;
            move_toward(work, shape, &scene, target, speed * scene.dt_s);
            let passes = scene.check(work, shape, trans).is_ok_and(|r| r.passes());
            passes.then_some(Purified::SUPPRESSED)
        } else {
            None
        };
        match proposal.filter(|_| !is_hold(work, shape, &scene, trans)) {
            Some(bits) => Ok((meta, bits)),
            None => Err(StageOutcome::Escalated),
        }
    }

    /// Runs the fallback stage: commands a resolving proposal, or moves on.
    pub(super) fn run_fallback(&mut self, now: u64, sink: &mut dyn CommandSink) {
        match self.fallback_proposal(now) {
            Ok((meta, bits)) => self.approve(now, meta, Source::None, bits, sink),
            Err(outcome) => self.escalate(now, outcome, sink),
        }
    }
}
