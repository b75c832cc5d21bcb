//! The router's memory of inputs that arrive on their own schedule: the latest `context` per
//! source, the episodes (see `episodes.rs`), recent `robot_state` frames by time, and a few recent
//! monitor results. Fixed-size arrays, filled in place, so storing allocates nothing.
//!
//! Data flow: the state machine files every valid frame here and looks up what one attempt
//! needs when it judges it: `robot_state` by the nearest `t_capture_ns` within a tolerance
//! (DESIGN §1), `context` and the instruction by episode id, a monitor result by the full step
//! identity (episode, step, attempt, source).

use ipc_schemas::{ContextHeader, MonitorHeader, RobotStateHeader, Source};

use super::episodes::Episodes;
use super::transitions::Start;
use crate::timering::{TimeRing, Timed};

/// Recent monitor results kept (results may arrive before their chunk).
const MONITOR_SLOTS: usize = 8;

/// An attempt's identity: (episode, step, attempt, source).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Identity {
    pub episode: u64,
    pub step: u64,
    pub attempt: u32,
    pub source: Source,
}

impl Identity {
    pub fn of(c: &ipc_schemas::Common) -> Option<Identity> {
        Some(Identity {
            episode: c.episode,
            step: c.step,
            attempt: c.attempt,
            source: Source::try_from(c.source).ok()?,
        })
    }
}

fn slot(source: Source) -> Option<usize> {
    match source {
        Source::Base => Some(0),
        Source::Strong => Some(1),
        Source::None => None,
    }
}

/// A robot state as the router keeps it: when, and the tool's state then.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobotSample {
    /// The state's `t_capture_ns`.
    pub t_ns: u64,
    pub start: Start,
}

impl RobotSample {
    pub fn of(r: &RobotStateHeader) -> RobotSample {
        RobotSample {
            t_ns: r.common.t_capture_ns,
            start: start_of(r),
        }
    }
}

/// Most robot states a ring keeps (config validation keeps real configurations well below).
pub const MAX_ROBOT_SAMPLES: usize = crate::timering::MAX_SAMPLES;

impl Timed for RobotSample {
    fn t_ns(&self) -> u64 {
        self.t_ns
    }
}

/// What the router remembers.
#[derive(Clone, Debug)]
pub struct Store {
    contexts: [Option<ContextHeader>; 2],
    pub episodes: Episodes,
    robot: TimeRing<RobotSample>,
    /// (arrival, result).
    monitors: [Option<(u64, MonitorHeader)>; MONITOR_SLOTS],
    monitor_next: usize,
}

impl Store {
    /// A store that keeps robot states `span_ns` back for matching within `tolerance_ns`.
    pub fn new(span_ns: u64, tolerance_ns: u64) -> Store {
        Store {
            contexts: [None; 2],
            episodes: Episodes::default(),
            robot: TimeRing::new(
                span_ns,
                tolerance_ns,
                RobotSample {
                    t_ns: 0,
                    start: Start::default(),
                },
            ),
            monitors: [None; MONITOR_SLOTS],
            monitor_next: 0,
        }
    }
}

/// The start state a robot state describes.
pub fn start_of(r: &RobotStateHeader) -> Start {
    Start {
        position: r.ee_pose.position,
        quat_xyzw: r.ee_pose.quat_xyzw,
        gripper_closed: r.gripper_closed == 1,
        drift: Default::default(),
    }
}

impl Store {
    pub fn put_context(&mut self, h: &ContextHeader) {
        if let Some(i) = Source::try_from(h.common.source).ok().and_then(slot) {
            self.contexts[i] = Some(*h);
        }
    }

    /// The context `source` published for `episode`.
    pub fn context(&self, source: Source, episode: u64) -> Option<&ContextHeader> {
        slot(source)
            .and_then(|i| self.contexts[i].as_ref())
            .filter(|c| c.common.episode == episode)
    }

    /// The latest context of `source`, whatever its episode (for hold commands only: a hold
    /// needs the decoding block's layout, not the episode's scene).
    pub fn any_context(&self, source: Source) -> Option<&ContextHeader> {
        slot(source).and_then(|i| self.contexts[i].as_ref())
    }

    /// Files a robot state that arrived at `now`; false (nothing filed) when it claims a time
    /// more than `tolerance_ns` in the future: such a state would otherwise be the nearest
    /// match, or the newest, for ever.
    pub fn put_robot(&mut self, h: &RobotStateHeader, now: u64, tolerance_ns: u64) -> bool {
        self.robot.push(RobotSample::of(h), now, tolerance_ns)
    }

    /// The robot state nearest `t_capture_ns`, within `tolerance_ns`.
    pub fn robot_at(&self, t_capture_ns: u64, tolerance_ns: u64) -> Option<RobotSample> {
        self.robot.at(t_capture_ns, tolerance_ns)
    }

    /// The robot state that arrived last, when it describes the robot within `tolerance_ns`
    /// of `now`: the pose a proposal made now (fallback, hold) starts from. None when the
    /// controller's last report is stale.
    pub fn current_robot(&self, now: u64, tolerance_ns: u64) -> Option<RobotSample> {
        self.robot.current(now, tolerance_ns)
    }

    /// Files a result that arrived at `now`.
    pub fn put_monitor(&mut self, h: &MonitorHeader, now: u64) {
        self.monitors[self.monitor_next] = Some((now, *h));
        self.monitor_next = (self.monitor_next + 1) % MONITOR_SLOTS;
    }

    /// The newest result for `id` that arrived at or after `not_before_ns` (when its attempt
    /// began): a result from before then cannot have judged the attempt.
    pub fn monitor(&self, id: Identity, not_before_ns: u64) -> Option<&MonitorHeader> {
        (0..MONITOR_SLOTS)
            .map(|k| (self.monitor_next + MONITOR_SLOTS - 1 - k) % MONITOR_SLOTS)
            .filter_map(|i| self.monitors[i].as_ref())
            .find(|(t, m)| *t >= not_before_ns && Identity::of(&m.common) == Some(id))
            .map(|(_, m)| m)
    }

    /// Whether a result kept for step `step` of `episode` (any attempt, source or digest)
    /// raises the SAFE alarm.
    pub fn alarm_for(&self, episode: u64, step: u64) -> bool {
        self.monitors.iter().flatten().any(|(_, m)| {
            (m.common.episode, m.common.step) == (episode, step) && super::verdict::raises_alarm(m)
        })
    }

    /// The instruction of `episode` while it is the one the operator started.
    pub fn instruction(&self, episode: u64) -> Option<u64> {
        self.episodes.instruction(episode)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robot_states_are_matched_by_capture_time_and_future_ones_refused() {
        const MS: u64 = 1_000_000;
        let tol = 50 * MS;
        let mut store = Store::new(600 * MS, tol);
        let mut h = RobotStateHeader::default();
        h.ee_pose.quat_xyzw = [0.0, 0.0, 0.0, 1.0];
        for k in 0..100 {
            h.common.t_capture_ns = 10_000 * MS + k * 10 * MS;
            h.ee_pose.position = [k as f32, 0.0, 0.0];
            assert!(store.put_robot(&h, h.common.t_capture_ns, tol));
        }
        let now = h.common.t_capture_ns;
        let got = store.robot_at(now - 300 * MS, tol).map(|r| r.t_ns);
        assert!(
            got.is_some_and(|t| t.abs_diff(now - 300 * MS) <= tol / 2),
            "{got:?}"
        );
        assert_eq!(
            store.current_robot(now, tol).map(|r| r.start.position[0]),
            Some(99.0)
        );
        h.common.t_capture_ns = now + tol + 1;
        assert!(!store.put_robot(&h, now, tol), "from the future");
    }
}
