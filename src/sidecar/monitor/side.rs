//! The inputs from outside the VLA that an attempt is judged with — the step's `robot_state`
//! and the episode's `context` — and the waiting that keeps a verdict independent of their
//! arrival order. An attempt learns its robot state once the stream has passed its capture
//! time ([`crate::timeline`]); its chunk is kept raw until both are there, then decoded into
//! the chunk's motion. Each arriving `robot_state` or `context` resumes the open attempts it
//! completes; at the deadline, what is still missing is judged missing.

use ipc_schemas::{ActionHeader, ContextHeader, Dtype, Reason, RobotStateHeader};

use super::{ChunkShape, Monitor, ResultSink, RobotAt};
use crate::clock::Clock;
use crate::kernels::convert::to_f32;
use crate::kernels::decode::{chunk_motion, decode_chunk};
use crate::timeline::{Match, NoMatch};

impl<C: Clock> Monitor<C> {
    /// Files a `robot_state` and resumes the attempts whose robot state it settles.
    pub(super) fn robot_state(&mut self, h: &RobotStateHeader, sink: &mut dyn ResultSink) {
        let now = self.clock.now_ns();
        if let Err(refused) = self.robot.push(*h, now) {
            return self.counters.reject(refused.kind());
        }
        for i in 0..self.join.capacity() {
            if self.join.key(i).is_some() && matches!(self.join.state(i).robot, RobotAt::Waiting) {
                self.match_robot(i);
            }
        }
        // In step order (see `resume`); advancing one whose robot state came earlier changes
        // nothing.
        self.resume(
            |m, i, _| !matches!(m.join.state(i).robot, RobotAt::Waiting),
            sink,
        );
    }

    /// Keeps a `context` and resumes the attempts of its episode.
    pub(super) fn context(&mut self, h: &ContextHeader, masks: &[u8], sink: &mut dyn ResultSink) {
        if self.contexts.put(h, masks).is_err() {
            return self.counters.reject("above_limit");
        }
        let c = h.common;
        self.resume(
            |m, i, k| {
                k.episode == c.episode && m.join.state(i).common.t_capture_ns >= c.t_capture_ns
            },
            sink,
        );
    }

    /// Settles attempt `i`'s robot state if the stream has passed its capture time.
    pub(super) fn match_robot(&mut self, i: usize) {
        let t = self.join.state(i).common.t_capture_ns;
        let at = match self.robot.at(t) {
            Match::Found(r) => RobotAt::Found(r),
            Match::None(why) => RobotAt::Missing(why),
            Match::Pending => return,
        };
        self.join.state_mut(i).robot = at;
    }

    /// Keeps the chunk's raw rows in the attempt's slot (validated: f32, `rows × dim`).
    pub(super) fn keep_chunk(&mut self, i: usize, h: &ActionHeader, actions: &[u8]) {
        let shape = ChunkShape {
            rows: h.chunk_len as usize,
            exec: h.exec_horizon as usize,
            dim: h.action_dim as usize,
        };
        let s = self.join.state_mut(i);
        let n = shape.rows * shape.dim;
        let Some(raw) = s.chunk.get_mut(..n) else {
            return self.fault(i, "above_limit", Reason::REJECTED_INPUT);
        };
        if to_f32(actions, Dtype::F32, raw).is_err() {
            return self.fault(i, "payload_length", Reason::REJECTED_INPUT);
        }
        s.chunk_shape = Some(shape);
    }

    /// Whether what scoring M_t needs from outside the VLA is there: the attempt's robot state
    /// settled and its episode's context.
    pub(super) fn side_ready(&self, i: usize) -> bool {
        let s = self.join.state(i);
        !matches!(s.robot, RobotAt::Waiting)
            && self
                .contexts
                .at(s.common.episode, s.common.t_capture_ns)
                .is_some()
    }

    /// The attempt's robot state, or the fault that says why it has none (`last`: it will
    /// not come any more). None: still waiting.
    pub(super) fn robot_of(
        &self,
        i: usize,
        last: bool,
    ) -> Option<Result<RobotStateHeader, &'static str>> {
        match self.join.state(i).robot {
            RobotAt::Found(r) => Some(Ok(r)),
            RobotAt::Missing(why) => Some(Err(why.kind())),
            RobotAt::Waiting if last => Some(Err(NoMatch::Late.kind())),
            RobotAt::Waiting => None,
        }
    }

    /// Decodes the kept chunk with the episode's context and finds its motion from the tool
    /// pose of the attempt's robot state, once both are there (or faults, when `last`).
    pub(super) fn try_motion(&mut self, i: usize, last: bool) {
        let s = self.join.state(i);
        let Some(shape) = s.chunk_shape.filter(|_| !s.moved) else {
            return;
        };
        let c = s.common;
        let decoding = match self.contexts.at(c.episode, c.t_capture_ns) {
            Some((ctx, _)) => ctx.decoding,
            None if last => {
                self.join.state_mut(i).moved = true;
                return self.fault(i, "no_context", Reason::MISSING_INPUT);
            }
            None => return,
        };
        let robot = match self.robot_of(i, last) {
            Some(Ok(r)) => r,
            Some(Err(kind)) => {
                self.join.state_mut(i).moved = true;
                return self.fault(i, kind, Reason::MISSING_INPUT);
            }
            None => return,
        };
        let t0 = self.clock.now_ns();
        let n = shape.rows * shape.dim;
        let slot = self.join.state_mut(i);
        slot.moved = true;
        let (Some(raw), Some(decoded)) = (slot.chunk.get(..n), self.decoded.get_mut(..n)) else {
            return self.fault(i, "above_limit", Reason::REJECTED_INPUT);
        };
        let motion = decode_chunk(raw, shape.rows, &decoding, decoded)
            .and_then(|()| chunk_motion(decoded, shape.exec, &decoding, robot.ee_pose.quat_xyzw));
        match motion {
            Ok(m) => {
                let holding = robot.gripper_closed == 1;
                slot.motion = Some((m, robot.ee_pose.position, holding));
            }
            Err(_) => self.fault(i, "decode", Reason::REJECTED_INPUT),
        }
        let dt = self.clock.now_ns() - t0;
        let p = &mut self.join.state_mut(i).partial;
        p.compute_ns[0] += dt;
        p.compute_ns[3] += dt;
    }
}
