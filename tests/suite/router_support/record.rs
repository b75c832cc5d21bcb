//! The property tests' record of what was fed and the checks of every output against it: the
//! router's rules restated from the inputs alone (when a step begins, until when a result
//! counts, what an approval needs), with [`super::oracle`] for the policy in f64.

use std::collections::{HashMap, HashSet};

use super::oracle::{self, Pose, Space};
use super::{Event, MS};
use ipc_schemas::*;
use vigil::router::{AlertKind, RouterConfig};

pub type Key = (u64, u64, u32, u32);

pub fn key_of(c: &Common) -> Key {
    (c.episode, c.step, c.attempt, c.source)
}

/// A robot state as fed: (fed at, its t_capture_ns, the pose it states, whether true).
pub type Report = (u64, u64, Pose, bool);

/// What the oracle remembers of the inputs, and checks the outputs against.
pub struct Oracle {
    pub cfg: RouterConfig,
    pub thresholds: Option<u64>,
    pub policy: vigil::policy::Policy,
    pub space: Space,
    /// (fed at, identity, digest).
    pub frames: Vec<(u64, Key, u64)>,
    pub monitors: Vec<(u64, MonitorHeader)>,
    pub reports: Vec<Report>,
    /// The current episode and whether its instruction is authorised.
    pub episode: Option<(u64, bool)>,
    pub last_step: HashMap<u64, u64>,
    /// Steps begun: when, and whether in shadow mode.
    pub started: HashMap<(u64, u64), (u64, bool)>,
    pub requested: HashMap<Key, u64>,
    pub decided: HashSet<(u64, u64)>,
    pub shadow: bool,
    pub latched: bool,
    pub dead_since: Option<u64>,
}

impl Oracle {
    /// A valid first chunk was fed at `t`: whether it begins a step (the router's rule,
    /// restated from the inputs).
    pub fn first_chunk(&mut self, t: u64, episode: u64, step: u64) {
        let current = self.episode.is_some_and(|(e, _)| e == episode);
        let after = self.last_step.get(&episode).is_none_or(|l| step > *l);
        let running = self.started.contains_key(&(episode, step));
        if current && after && !running {
            self.last_step.insert(episode, step);
            self.started.insert((episode, step), (t, self.shadow));
        }
    }

    /// The controller's last accepted word, when it is true and recent at `t`. A report is
    /// accepted when it is not from the future of its arrival and not older than the newest
    /// accepted before it (a stream is kept in its own order, `vigil::timeline`).
    pub fn true_pose(&self, t: u64) -> Option<Pose> {
        let tol = self.cfg.deadlines.robot_state_tolerance_ns;
        let mut newest: Option<&(u64, u64, Pose, bool)> = None;
        for r in &self.reports {
            let (fed, at, _, _) = *r;
            if at <= fed + tol && newest.is_none_or(|n| at >= n.1) {
                newest = Some(r);
            }
        }
        let last = newest?;
        (last.3 && last.1.abs_diff(t) <= tol).then_some(last.2)
    }

    /// Until when a result for `key` counts, and since when.
    pub fn window(&self, key: Key, t_capture: u64) -> Option<(u64, u64)> {
        let d = &self.cfg.deadlines;
        let begun = self.started.get(&(key.0, key.1))?.0;
        let step_end = begun + d.step_ns;
        if key.2 == 0 && key.3 == u32::from(Source::Base) {
            Some((t_capture, (begun + d.check_ns).min(step_end)))
        } else {
            let budget = if key.3 == u32::from(Source::Strong) {
                d.strong_ns
            } else {
                d.repeat_ns
            };
            let asked = *self.requested.get(&key)?;
            Some((asked, (asked + budget).min(step_end)))
        }
    }

    pub fn approval(&self, t: u64, h: &CommandHeader, chunk: &[f32]) {
        let c = &h.common;
        let d = &self.cfg.deadlines;
        assert!(h.valid_until_ns > t, "valid-until in the past");
        assert_eq!(
            self.episode,
            Some((c.episode, true)),
            "approved outside the started, authorised episode"
        );
        assert!(
            c.t_capture_ns <= t + d.robot_state_tolerance_ns
                && t - c.t_capture_ns.min(t) <= d.max_observation_age_ns,
            "approved an observation {} ms old",
            (t - c.t_capture_ns.min(t)) / MS
        );
        let tol = d.robot_state_tolerance_ns;
        assert!(
            self.reports
                .iter()
                .any(|(fed, at, _, _)| *at <= fed + tol && at.abs_diff(c.t_capture_ns) <= tol),
            "no robot state near the observation's capture"
        );
        let pose = self
            .true_pose(t)
            .expect("approved without a true, recent robot state");
        let dt = h.control_period_ns as f64 * 1e-9;
        if let Err(e) = oracle::satisfies(&self.policy, self.space, chunk, dt, pose) {
            panic!("approved a chunk that violates the policy: {e}\n{h:?}\n{chunk:?}");
        }
        // An alarm counts from the step's beginning: a result that came before it (an episode
        // id the operator starts again, say) judged frames the router never took as this step.
        let begun = self.started.get(&(c.episode, c.step)).map_or(0, |s| s.0);
        assert!(
            !self.monitors.iter().any(|(tm, m)| {
                (begun..=t).contains(tm)
                    && (m.common.episode, m.common.step) == (c.episode, c.step)
                    && oracle::alarms(m)
                    && !m.lift.is_nan()
            }),
            "approved after a SAFE alarm for the step"
        );
        let fallback = h.produced_by == u32::from(Source::None);
        let monitored = fallback
            || h.produced_by == u32::from(Source::Base)
            || h.produced_by == u32::from(Source::Strong) && self.cfg.hierarchy.strong_monitored;
        let source = if fallback {
            u32::from(Source::Base)
        } else {
            h.produced_by
        };
        let key = (c.episode, c.step, c.attempt, source);
        if let Some(dead) = self.dead_since {
            let alive = self.monitors.iter().any(|(tm, m)| {
                *tm <= t
                    && self
                        .window(key_of(&m.common), m.common.t_capture_ns)
                        .is_some_and(|(since, _)| since > dead)
            });
            assert!(alive, "approved while the sidecar may be dead");
        }
        let (since, until) = self
            .window(key, c.t_capture_ns)
            .expect("approved an attempt that was never asked for");
        let fed = self
            .frames
            .iter()
            .any(|(tf, k, dg)| *k == key && *dg == h.chunk_digest && *tf < until);
        assert!(fed, "approved a digest no chunk of {key:?} had");
        if !monitored {
            let heard = self.monitors.iter().any(|(tm, m)| {
                *tm <= t
                    && (m.common.episode, m.common.step) == (c.episode, c.step)
                    && m.common.source == u32::from(Source::Base)
                    && validate::validate_monitor(
                        m,
                        &[],
                        &Expect {
                            source: None,
                            model_id: None,
                        },
                    )
                    .is_ok()
            });
            assert!(
                heard,
                "approved the stronger model's chunk in a step the sidecar never judged"
            );
            return;
        }
        let judged = self.monitors.iter().any(|(tm, m)| {
            key_of(&m.common) == key
                && m.chunk_digest == h.chunk_digest
                && since <= *tm
                && *tm < until
                && (oracle::good(m, &self.cfg, self.thresholds)
                    || fallback && oracle::moves_on_distance(m, &self.cfg, self.thresholds))
        });
        assert!(
            judged,
            "approved {key:?} without a fresh, good result for its digest"
        );
    }

    /// In shadow mode the command is the step's first chunk, unchanged, from the check stage.
    fn shadow_command(&self, h: &CommandHeader) {
        let c = &h.common;
        let first = (c.episode, c.step, 0, u32::from(Source::Base));
        assert_eq!((c.attempt, c.source), (0, u32::from(Source::Base)), "{h:?}");
        assert_eq!(
            (h.stage, h.produced_by, h.purified),
            (Stage::Check.into(), Source::Base.into(), 0),
            "shadow: not the VLA's chunk unchanged: {h:?}"
        );
        assert!(
            self.frames
                .iter()
                .any(|(_, k, dg)| *k == first && *dg == h.chunk_digest),
            "shadow: a command for a digest the step's first chunk did not have"
        );
    }

    pub fn observe(&mut self, t: u64, events: Vec<Event>) {
        for e in events {
            match e {
                Event::Alert(a) => match a.kind {
                    AlertKind::LatchedStop(_) => self.latched = true,
                    AlertKind::Rearmed => self.latched = false,
                    AlertKind::WouldHaveStopped(_) => {}
                },
                Event::Command(h, chunk) => {
                    assert!(!self.latched, "a command while latched: {h:?}");
                    if h.stage == u32::from(Stage::Refuse) {
                        let pose = self
                            .true_pose(t)
                            .expect("a safe stop without a true, recent robot state");
                        assert!(
                            oracle::is_hold(self.space, &chunk, pose),
                            "a safe stop that moves: {chunk:?} at {pose:?}"
                        );
                        continue;
                    }
                    let step = (h.common.episode, h.common.step);
                    let (_, shadow) = *self
                        .started
                        .get(&step)
                        .expect("a command for a step that never began");
                    assert!(
                        !self.decided.contains(&step),
                        "a command after the decision"
                    );
                    assert!(chunk.iter().all(|v| v.is_finite()), "{chunk:?}");
                    if shadow {
                        self.shadow_command(&h);
                    } else {
                        self.approval(t, &h, &chunk);
                    }
                }
                Event::Rerun(r) => {
                    self.requested.insert(key_of(&r.common), t);
                }
                Event::Decision(d) => {
                    let step = (d.episode, d.step);
                    assert!(
                        self.started.contains_key(&step),
                        "a decision for a step that never began: {step:?}"
                    );
                    assert!(self.decided.insert(step), "two decisions for {step:?}");
                }
            }
        }
    }
}
