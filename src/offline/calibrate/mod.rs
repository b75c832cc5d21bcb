//! Calibration (docs/OFFLINE.md "calibrate"): thresholds at a user's α from episodes the monitors
//! scored — recorded logs (live results or a replay's), or the simulator's episodes run
//! in-process — with the guarantee each trigger needs, and their evaluation on held-out
//! episodes.
//!
//! Data flow: each episode's results (the base VLA's first attempt of every step) become an
//! [`Episode`] of per-step scores with its label (success, failure mode); the episodes split
//! into calibration and held-out sets by a seeded hash of their key. [`fit`] reads each
//! trigger's statistic off the calibration episodes, as its [`Trigger`] declares it: the
//! step-level triggers (probe per phase, attention on approach and grasp steps, where Ω is
//! defined) by conformal risk control of the per-step rate the router's cost model prices; the
//! SAFE alarm, an episode-level signal, by split conformal on each clean episode's largest
//! score and, beside it, by SAFE's functional band. [`evaluate`] then reports, on the held-out
//! episodes, both rates of every threshold (per step, per episode), detection per failure
//! mode with Wilson intervals, ROC-AUC and the mean detection time. The kernels are in
//! [`conformal`]; nothing here knows about iceoryx2 or files.

pub mod conformal;
pub mod evaluate;
pub mod fit;
pub mod logs;
pub mod report;

use ipc_schemas::{MonitorHeader, Phase, Source, Validity};
use serde::Serialize;

use crate::sidecar::lift_median::LiftMedian;

/// One step's scores, as the live triggers read them (NaN: not valid at that step).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct StepScores {
    pub step: u64,
    /// `Phase` code of the probe's distance (0 when no distance was valid).
    pub phase: u32,
    pub d_t: f32,
    /// The attention trigger's statistic: the median lift over the window ending at the step.
    pub lift: f32,
    pub safe: f32,
}

/// One episode: its label and its steps in order.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Episode {
    /// Which run the episode belongs to (episode ids repeat across runs).
    pub run: String,
    pub episode: u64,
    pub success: bool,
    /// `clean` (healthy, successful), a failure mode's name, or `failure` when the log has no
    /// simulator truth.
    pub group: String,
    pub steps: Vec<StepScores>,
}

impl Episode {
    /// An episode from its monitor results: the base VLA's first attempt of each step (what
    /// the VLA itself did; re-runs are the router's answer to a trigger), the lift taken as the
    /// live trigger takes it, a median over `lift_window` attention-valid steps.
    pub fn from_results(
        run: &str,
        episode: u64,
        success: bool,
        group: &str,
        results: &[MonitorHeader],
        lift_window: u32,
    ) -> Episode {
        let mut firsts: Vec<&MonitorHeader> = results
            .iter()
            .filter(|m| m.common.attempt == 0 && m.common.source == Source::Base as u32)
            .collect();
        firsts.sort_by_key(|m| m.common.step);
        firsts.dedup_by_key(|m| m.common.step);
        let mut window = LiftMedian::default();
        let steps = firsts
            .into_iter()
            .map(|m| {
                let valid = |bit: u32| m.valid & bit != 0;
                let lift = if valid(Validity::ATTENTION) {
                    window.push(m.lift);
                    window.median(lift_window as usize).unwrap_or(f32::NAN)
                } else {
                    f32::NAN
                };
                StepScores {
                    step: m.common.step,
                    phase: if valid(Validity::DISTANCE) {
                        m.phase
                    } else {
                        0
                    },
                    d_t: if valid(Validity::DISTANCE) {
                        m.d_t
                    } else {
                        f32::NAN
                    },
                    lift,
                    safe: if valid(Validity::SAFE) {
                        m.safe_score
                    } else {
                        f32::NAN
                    },
                }
            })
            .collect();
        Episode {
            run: run.to_string(),
            episode,
            success,
            group: group.to_string(),
            steps,
        }
    }

    /// Whether the episode calibrates false alarms: healthy and successful.
    pub fn clean(&self) -> bool {
        self.group == "clean"
    }

    /// Whether the episode calibrates misses and counts as a detection target.
    pub fn failed(&self) -> bool {
        !self.success
    }

    /// The SAFE scores by step index (NaN for a step without one), as the band reads them.
    pub fn safe_by_step(&self) -> Vec<f32> {
        let len = self.steps.last().map_or(0, |s| s.step as usize + 1);
        let mut out = vec![f32::NAN; len];
        for s in &self.steps {
            out[s.step as usize] = s.safe;
        }
        out
    }
}

/// The level a trigger's guarantee is stated at.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Level {
    /// The expected fraction of a clean episode's eligible steps that trigger (what a step-level
    /// trigger costs: one purification per step).
    Step,
    /// The probability that a clean episode alarms at all (what an episode-level alarm costs:
    /// the episode).
    Episode,
}

/// One trigger, declared once: its threshold's key, the steps it is defined on, the direction
/// of its test and the level of its guarantee. A new monitor is one more entry.
#[derive(Clone, Copy, Debug)]
pub struct Trigger {
    /// The key in `[thresholds]`.
    pub key: &'static str,
    pub level: Level,
    /// Alarms below the threshold (`x < τ`) rather than above (`x > τ`).
    pub low_is_bad: bool,
    /// The share of the level's α it gets (the union bound over triggers of one level).
    pub share: f64,
    /// The step's score for this trigger, or None where the trigger is not defined.
    pub score: fn(&StepScores) -> Option<f32>,
}

fn finite_or_inf(x: f32) -> Option<f32> {
    (!x.is_nan()).then_some(x)
}

/// The triggers vigil calibrates. The step-level shares sum to 1: a step is in one probe
/// phase at most, and is eligible for attention, so the expected fraction of approach and
/// grasp steps with any trigger is at most α (E[F_approach] + E[F_grasp] + E[F_attention]).
pub const TRIGGERS: [Trigger; 4] = [
    Trigger {
        key: "probe_approach_m",
        level: Level::Step,
        low_is_bad: false,
        share: 0.25,
        score: |s| {
            (s.phase == Phase::Approach as u32)
                .then_some(s.d_t)
                .and_then(finite_or_inf)
        },
    },
    Trigger {
        key: "probe_close_m",
        level: Level::Step,
        low_is_bad: false,
        share: 0.25,
        score: |s| {
            (s.phase == Phase::Grasp as u32)
                .then_some(s.d_t)
                .and_then(finite_or_inf)
        },
    },
    Trigger {
        key: "min_lift",
        level: Level::Step,
        low_is_bad: true,
        share: 0.5,
        score: |s| {
            crate::sidecar::result::attention_defined(s.phase)
                .then_some(s.lift)
                .and_then(finite_or_inf)
        },
    },
    Trigger {
        key: "safe_alarm",
        level: Level::Episode,
        low_is_bad: false,
        share: 1.0,
        score: |s| finite_or_inf(s.safe),
    },
];

impl Trigger {
    /// The trigger's scores over an episode's eligible steps, in order.
    pub fn scores(&self, e: &Episode) -> Vec<f32> {
        e.steps.iter().filter_map(self.score).collect()
    }

    /// Whether `x` alarms at threshold `t`.
    pub fn alarms(&self, x: f32, t: f32) -> bool {
        if self.low_is_bad {
            x < t
        } else {
            x > t
        }
    }

    /// The episode's most alarming score (largest, or smallest for a low-is-bad trigger);
    /// None with no eligible step.
    pub fn extreme(&self, e: &Episode) -> Option<f32> {
        let s = self.scores(e);
        if s.is_empty() {
            return None;
        }
        Some(if self.low_is_bad {
            s.iter().copied().fold(f32::INFINITY, f32::min)
        } else {
            s.iter().copied().fold(f32::NEG_INFINITY, f32::max)
        })
    }
}

/// The trigger named `key`.
pub fn trigger(key: &str) -> Option<&'static Trigger> {
    TRIGGERS.iter().find(|t| t.key == key)
}
