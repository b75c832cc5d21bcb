//! The router's memory of inputs that arrive on their own schedule: the latest `context` per
//! source, the episodes (see `episodes.rs`), recent `robot_state` frames by time, and a few recent
//! monitor results. Fixed-size arrays, filled in place, so storing allocates nothing.
//!
//! Data flow: the state machine files every valid frame here and looks up what one attempt
//! needs when it judges it: `robot_state` by capture time with the one matching rule of
//! [`crate::timeline`] (docs/ARCHITECTURE.md), `context` and the instruction by episode id, a
//! monitor result by the full step identity (episode, step, attempt, source).

use ipc_schemas::{ContextHeader, MonitorHeader, RobotStateHeader, Source};

use super::episodes::Episodes;
use super::transitions::Start;
use crate::timeline::{Match, Timed, Timeline};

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

/// Robot states kept: every one (4 s of a 1 kHz controller).
pub const ROBOT_SAMPLES: usize = 4096;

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
    robot: Timeline<RobotSample>,
    /// (arrival, result).
    monitors: [Option<(u64, MonitorHeader)>; MONITOR_SLOTS],
    monitor_next: usize,
}

impl Store {
    /// A store that matches robot states within `tolerance_ns` of a capture.
    pub fn new(tolerance_ns: u64) -> Store {
        Store {
            contexts: [None; 2],
            episodes: Episodes::default(),
            robot: Timeline::new(
                ROBOT_SAMPLES,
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
    /// more than the tolerance in the future (it would be the match for ever) or is older than
    /// one filed before (a stream is kept in its own order).
    pub fn put_robot(&mut self, h: &RobotStateHeader, now: u64) -> bool {
        self.robot.push(RobotSample::of(h), now).is_ok()
    }

    /// The robot state of a capture at `t_capture_ns` (the latest at or before it, within the
    /// tolerance). While the stream has not passed the capture yet, the newest state if it
    /// qualifies: the router judges a chunk now, from the robot as it is now
    /// ([`Store::current_robot`]), so this only says the controller reported near the capture.
    pub fn robot_at(&self, t_capture_ns: u64) -> Option<RobotSample> {
        match self.robot.at(t_capture_ns) {
            Match::Found(r) => Some(r),
            Match::None(_) => None,
            Match::Pending => self.robot.newest().filter(|r| {
                r.t_ns <= t_capture_ns && t_capture_ns - r.t_ns <= self.robot.tolerance_ns()
            }),
        }
    }

    /// The newest robot state, when it describes the robot within the tolerance of `now`: the
    /// pose a proposal made now (fallback, hold) starts from. None when the controller's last
    /// report is stale.
    pub fn current_robot(&self, now: u64) -> Option<RobotSample> {
        self.robot.current(now)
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
        let mut store = Store::new(tol);
        let mut h = RobotStateHeader::default();
        h.ee_pose.quat_xyzw = [0.0, 0.0, 0.0, 1.0];
        for k in 0..100 {
            h.common.t_capture_ns = 10_000 * MS + k * 10 * MS;
            h.ee_pose.position = [k as f32, 0.0, 0.0];
            assert!(store.put_robot(&h, h.common.t_capture_ns));
        }
        let now = h.common.t_capture_ns;
        // The latest at or before the capture, never a nearer later one.
        let got = store.robot_at(now - 305 * MS).map(|r| r.t_ns);
        assert_eq!(got, Some(now - 310 * MS));
        assert_eq!(store.robot_at(now + 20 * MS).map(|r| r.t_ns), Some(now));
        assert!(
            store.robot_at(now + 60 * MS).is_none(),
            "older than the tolerance"
        );
        assert_eq!(
            store.current_robot(now).map(|r| r.start.position[0]),
            Some(99.0)
        );
        h.common.t_capture_ns = now + tol + 1;
        assert!(!store.put_robot(&h, now), "from the future");
        h.common.t_capture_ns = now - 1;
        assert!(!store.put_robot(&h, now), "out of order");
    }
}
