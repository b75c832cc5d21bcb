//! The router's memory of inputs that arrive on their own schedule: the latest `context` per
//! source, the current episode, a ring of recent `robot_state` frames, and a few recent
//! monitor results. Fixed-size arrays, filled in place, so storing allocates nothing.
//!
//! Data flow: the state machine files every valid frame here and looks up what one attempt
//! needs when it judges it: `robot_state` by the nearest `t_capture_ns` within a tolerance
//! (DESIGN §1), `context` and the instruction by episode id, a monitor result by the full step
//! identity (episode, step, attempt, source).

use ipc_schemas::{ContextHeader, MonitorHeader, RobotStateHeader, Source};

use super::transitions::Start;

/// Recent `robot_state` frames kept for matching.
const ROBOT_RING: usize = 32;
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

/// The episode the operator started.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodeInfo {
    pub episode: u64,
    pub instruction_id: u64,
}

fn slot(source: Source) -> Option<usize> {
    match source {
        Source::Base => Some(0),
        Source::Strong => Some(1),
        Source::None => None,
    }
}

/// What the router remembers.
#[derive(Clone, Debug)]
pub struct Store {
    contexts: [Option<ContextHeader>; 2],
    pub episode: Option<EpisodeInfo>,
    robot: [Option<RobotStateHeader>; ROBOT_RING],
    robot_next: usize,
    latest_robot: Option<RobotStateHeader>,
    monitors: [Option<MonitorHeader>; MONITOR_SLOTS],
    monitor_next: usize,
}

impl Default for Store {
    fn default() -> Self {
        Store {
            contexts: [None; 2],
            episode: None,
            robot: [None; ROBOT_RING],
            robot_next: 0,
            latest_robot: None,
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
        if h.common.t_capture_ns > now.saturating_add(tolerance_ns) {
            return false;
        }
        self.robot[self.robot_next] = Some(*h);
        self.robot_next = (self.robot_next + 1) % ROBOT_RING;
        // The latest by arrival, not by its own timestamp: the controller's last word, which
        // `current_robot` then refuses when it is not recent.
        self.latest_robot = Some(*h);
        true
    }

    /// The robot state nearest `t_capture_ns`, within `tolerance_ns`.
    pub fn robot_at(&self, t_capture_ns: u64, tolerance_ns: u64) -> Option<&RobotStateHeader> {
        self.robot
            .iter()
            .flatten()
            .map(|r| (r.common.t_capture_ns.abs_diff(t_capture_ns), r))
            .filter(|(d, _)| *d <= tolerance_ns)
            .min_by_key(|(d, _)| *d)
            .map(|(_, r)| r)
    }

    /// The robot state that arrived last, when it describes the robot within `tolerance_ns`
    /// of `now`: the pose a proposal made now (fallback, hold) starts from. None when the
    /// controller's last report is stale.
    pub fn current_robot(&self, now: u64, tolerance_ns: u64) -> Option<&RobotStateHeader> {
        self.latest_robot
            .as_ref()
            .filter(|r| r.common.t_capture_ns.abs_diff(now) <= tolerance_ns)
    }

    pub fn put_monitor(&mut self, h: &MonitorHeader) {
        self.monitors[self.monitor_next] = Some(*h);
        self.monitor_next = (self.monitor_next + 1) % MONITOR_SLOTS;
    }

    /// The newest monitor result for `id`.
    pub fn monitor(&self, id: Identity) -> Option<&MonitorHeader> {
        (0..MONITOR_SLOTS)
            .map(|k| (self.monitor_next + MONITOR_SLOTS - 1 - k) % MONITOR_SLOTS)
            .filter_map(|i| self.monitors[i].as_ref())
            .find(|m| Identity::of(&m.common) == Some(id))
    }

    /// The instruction of `episode` when the operator started it.
    pub fn instruction(&self, episode: u64) -> Option<u64> {
        self.episode
            .filter(|e| e.episode == episode)
            .map(|e| e.instruction_id)
    }
}
