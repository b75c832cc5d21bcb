//! Fitting: each [`Trigger`]'s threshold from the calibration episodes, at its share of its
//! level's α, by the method its level calls for, with the miss side beside it and SAFE's
//! functional band as the episode-level alternative.
//!
//! - Step-level triggers: [`conformal::risk_upper`] over the clean episodes' eligible steps, so
//!   E[fraction of a new clean episode's eligible steps that trigger] ≤ share · α_step.
//! - The SAFE alarm: [`conformal::split_upper`] over the clean episodes' largest scores, so
//!   P(a new clean episode alarms) ≤ α_episode; and a band fitted on two disjoint halves of the
//!   same clean episodes (shape, width), with the same guarantee, reported beside it.
//! - Miss side, when failed episodes exist: for each trigger alone, the loosest threshold at
//!   which a new failed episode goes without any alarm with probability ≤ β (its episode
//!   extreme, [`conformal::miss_upper`]); an episode is missed only when every trigger misses
//!   it, so each at β bounds the joint miss rate by β too.

use serde::Serialize;
use xxhash_rust::xxh3::Xxh3;

use super::conformal::{self, Band, ConformalError};
use super::{Episode, Level, Trigger, TRIGGERS};
use crate::sidecar::result::Thresholds;

/// What to calibrate for.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Settings {
    /// The step-level triggers' joint per-step false-alarm rate.
    pub alpha_step: f64,
    /// The episode-level alarm's false-alarm rate per clean episode.
    pub alpha_episode: f64,
    /// Miss rate for the miss side (failed episodes), when asked.
    pub miss: Option<f64>,
    /// Which side's thresholds go into the file.
    pub direction: Direction,
    /// The attention window the episodes were reduced with.
    pub lift_window: u32,
    pub version: u64,
}

/// Which error the written thresholds bound.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// False alarms on successful episodes (docs/OFFLINE.md's first form).
    FalseAlarm,
    /// Misses on failed episodes (the SAFE write-up's form).
    Miss,
}

/// Why calibration could not be done.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("no clean (successful, healthy) calibration episodes: false alarms need some")]
    NoClean,
    #[error("no failed calibration episodes: the miss side (--miss, --direction miss) needs some")]
    NoFailed,
    #[error(
        "{key}: {have} episodes with an eligible step for α = {alpha} ({share} of the {level} budget over {triggers} triggers); at that level {method} needs at least {need}: record more episodes or raise α"
    )]
    TooFew {
        key: &'static str,
        method: &'static str,
        level: &'static str,
        share: f64,
        triggers: usize,
        have: usize,
        need: usize,
        alpha: f64,
    },
    #[error("{0}")]
    Level(ConformalError),
}

/// One trigger's calibration.
#[derive(Clone, Debug, Serialize)]
pub struct Fitted {
    pub key: &'static str,
    pub level: Level,
    /// This trigger's own level (its share of α).
    pub alpha: f64,
    pub method: &'static str,
    /// The threshold as the method gives it (±∞ possible).
    pub threshold: f32,
    /// Calibration episodes with at least one eligible step.
    pub episodes: usize,
    /// The guarantee, as the method states it.
    pub guarantee: String,
    pub miss: Option<MissSide>,
}

/// A trigger's miss-side threshold.
#[derive(Clone, Debug, Serialize)]
pub struct MissSide {
    pub beta: f64,
    pub threshold: f32,
    pub episodes: usize,
    /// Whether the false-alarm threshold also meets the miss bound (both guarantees at once).
    pub both_hold: bool,
}

/// SAFE's functional band, fitted beside the constant threshold.
#[derive(Clone, Debug, Serialize)]
pub struct BandFit {
    pub alpha: f64,
    pub shape_episodes: usize,
    pub width_episodes: usize,
    pub band: Band,
}

/// The calibration: what goes into the thresholds file, and how each value was had.
#[derive(Clone, Debug, Serialize)]
pub struct Calibration {
    pub settings: Settings,
    pub thresholds: Thresholds,
    pub triggers: Vec<Fitted>,
    pub band: Option<BandFit>,
    pub clean: usize,
    pub failed: usize,
    /// xxh3-64 of the calibration episodes' labels and scores, in order.
    pub data_hash: String,
}

fn level_name(l: Level) -> &'static str {
    match l {
        Level::Step => "per-step",
        Level::Episode => "per-episode",
    }
}

/// The trigger's threshold as a thresholds file holds it: finite and ≥ 0. A trigger with no
/// threshold (no data, or +∞) never alarms: the largest f32 above, 0 below.
pub fn storable(t: &Trigger, x: Option<f32>) -> f32 {
    match x {
        Some(v) if v.is_finite() => v.max(0.0),
        Some(v) if t.low_is_bad && v == f32::INFINITY => f32::MAX,
        Some(v) if !t.low_is_bad && v == f32::NEG_INFINITY => 0.0,
        _ if t.low_is_bad => 0.0,
        _ => f32::MAX,
    }
}

/// Calibrates every trigger on `cal`.
pub fn fit(cal: &[Episode], s: &Settings) -> Result<Calibration, FitError> {
    let clean: Vec<&Episode> = cal.iter().filter(|e| e.clean()).collect();
    let failed: Vec<&Episode> = cal.iter().filter(|e| e.failed()).collect();
    if clean.is_empty() {
        return Err(FitError::NoClean);
    }
    if (s.miss.is_some() || s.direction == Direction::Miss) && failed.is_empty() {
        return Err(FitError::NoFailed);
    }
    let beta = s.miss.unwrap_or(s.alpha_step);
    let mut fitted = Vec::new();
    for t in &TRIGGERS {
        let (alpha, n_level) = match t.level {
            Level::Step => (s.alpha_step * t.share, count(Level::Step)),
            Level::Episode => (s.alpha_episode * t.share, count(Level::Episode)),
        };
        let too_few = |e: ConformalError| match e {
            ConformalError::TooFew { have, need, alpha } => FitError::TooFew {
                key: t.key,
                method: match t.level {
                    Level::Step => "conformal risk control",
                    Level::Episode => "split conformal",
                },
                level: level_name(t.level),
                share: t.share,
                triggers: n_level,
                have,
                need,
                alpha,
            },
            other => FitError::Level(other),
        };
        let units: Vec<Vec<f32>> = clean
            .iter()
            .map(|e| t.scores(e))
            .filter(|u| !u.is_empty())
            .collect();
        let (threshold, method, guarantee) = if units.is_empty() {
            (
                f32::NAN,
                "unused",
                "no calibration episode gave this trigger a score: it never alarms".to_string(),
            )
        } else {
            match t.level {
                Level::Step => {
                    let v = if t.low_is_bad {
                        conformal::risk_lower(&units, alpha)
                    } else {
                        conformal::risk_upper(&units, alpha)
                    }
                    .map_err(too_few)?;
                    (v, "conformal_risk_control", format!(
                        "E[fraction of a new clean episode's eligible steps that trigger] ≤ {alpha:.4}, on average over calibration sets of {} exchangeable episodes (≥ {:.4} without ties)",
                        units.len(),
                        (alpha - 2.0 / (units.len() as f64 + 1.0)).max(0.0)
                    ))
                }
                Level::Episode => {
                    let extremes: Vec<f32> = clean.iter().filter_map(|e| t.extreme(e)).collect();
                    let v = if t.low_is_bad {
                        conformal::split_lower(&extremes, alpha)
                    } else {
                        conformal::split_upper(&extremes, alpha)
                    }
                    .map_err(too_few)?;
                    (v, "split_conformal_episode_extreme", format!(
                        "P(a new clean episode alarms) ≤ {alpha:.4} and ≥ {:.4}, on average over calibration sets of {} exchangeable episodes (one draw's rate is Beta-distributed)",
                        (alpha - 1.0 / (extremes.len() as f64 + 1.0)).max(0.0),
                        extremes.len()
                    ))
                }
            }
        };
        let miss = if s.miss.is_some() || s.direction == Direction::Miss {
            let extremes: Vec<f32> = failed.iter().filter_map(|e| t.extreme(e)).collect();
            if extremes.is_empty() {
                None
            } else {
                let m = if t.low_is_bad {
                    conformal::miss_lower(&extremes, beta)
                } else {
                    conformal::miss_upper(&extremes, beta)
                }
                .map_err(too_few)?;
                let both_hold = !threshold.is_nan()
                    && if t.low_is_bad {
                        threshold >= m
                    } else {
                        threshold <= m
                    };
                Some(MissSide {
                    beta,
                    threshold: m,
                    episodes: extremes.len(),
                    both_hold,
                })
            }
        } else {
            None
        };
        fitted.push(Fitted {
            key: t.key,
            level: t.level,
            alpha,
            method,
            threshold,
            episodes: units.len(),
            guarantee,
            miss,
        });
    }
    let band = fit_safe_band(&clean, s.alpha_episode)?;
    let value = |key: &str| -> f32 {
        let (t, f) = TRIGGERS
            .iter()
            .zip(&fitted)
            .find(|(t, _)| t.key == key)
            .expect("every key is a trigger");
        let x = match s.direction {
            Direction::FalseAlarm => Some(f.threshold),
            Direction::Miss => f.miss.as_ref().map(|m| m.threshold),
        };
        storable(t, x.filter(|v| !v.is_nan()))
    };
    let thresholds = Thresholds {
        version: s.version,
        probe_approach_m: value("probe_approach_m"),
        probe_close_m: value("probe_close_m"),
        min_lift: value("min_lift"),
        safe_alarm: value("safe_alarm"),
        lift_window: s.lift_window,
        safe_band: Vec::new(),
    };
    Ok(Calibration {
        settings: *s,
        thresholds,
        triggers: fitted,
        band,
        clean: clean.len(),
        failed: failed.len(),
        data_hash: format!("{:016x}", data_hash(cal)),
    })
}

fn count(level: Level) -> usize {
    TRIGGERS.iter().filter(|t| t.level == level).count()
}

/// The band on the clean episodes' SAFE scores: even positions shape it, odd ones set its
/// width (the episodes are in the seeded order the split gave them). None without SAFE scores
/// or with too few episodes for the level (the constant threshold is still written).
fn fit_safe_band(clean: &[&Episode], alpha: f64) -> Result<Option<BandFit>, FitError> {
    let scored: Vec<Vec<f32>> = clean
        .iter()
        .map(|e| e.safe_by_step())
        .filter(|s| s.iter().any(|x| !x.is_nan()))
        .collect();
    let (shape, width): (Vec<_>, Vec<_>) = scored
        .into_iter()
        .enumerate()
        .partition(|(i, _)| i % 2 == 0);
    let shape: Vec<Vec<f32>> = shape.into_iter().map(|(_, s)| s).collect();
    let width: Vec<Vec<f32>> = width.into_iter().map(|(_, s)| s).collect();
    if shape.len() < 2 || width.len() < conformal::needed(alpha) {
        return Ok(None);
    }
    match conformal::fit_band(&shape, &width, alpha) {
        Ok(band) => Ok(Some(BandFit {
            alpha,
            shape_episodes: shape.len(),
            width_episodes: width.len(),
            band,
        })),
        Err(ConformalError::TooFew { .. }) => Ok(None),
        Err(e) => Err(FitError::Level(e)),
    }
}

/// The calibration data's hash: labels and scores in order, so a thresholds file names the
/// episodes it came from.
pub fn data_hash(cal: &[Episode]) -> u64 {
    let mut h = Xxh3::new();
    for e in cal {
        h.update(e.run.as_bytes());
        h.update(&e.episode.to_le_bytes());
        h.update(&[u8::from(e.success)]);
        h.update(e.group.as_bytes());
        for s in &e.steps {
            h.update(&s.step.to_le_bytes());
            h.update(&s.phase.to_le_bytes());
            for v in [s.d_t, s.lift, s.safe] {
                h.update(&v.to_bits().to_le_bytes());
            }
        }
    }
    h.digest()
}
