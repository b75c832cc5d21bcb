//! Thresholds from clean episodes, and detection rates at them (DESIGN §6 "calibrate").
//!
//! Each episode is reduced to the statistics its alarms depend on — the largest approach and
//! grasp distances, the smallest median lift over its attention windows (the lift itself with
//! a window of one), the largest SAFE score, over the steps whose score was valid. A threshold is the split-conformal quantile of that statistic over
//! successful calibration episodes: with n of them, the ⌈(n + 1)(1 − α)⌉-th smallest (or, for
//! the lift, largest), so a new clean episode exceeds it with probability at most α when
//! episodes are exchangeable. Each monitor's `α` is the combined one split over the
//! monitors (a union bound), so the combined false-alarm rate stays under the target.
//! [`detection`] then counts, per failure mode, the episodes with at least one trigger, with
//! Wilson 95% intervals.

use ipc_schemas::{MonitorHeader, Phase, Validity};
use serde::Serialize;

use super::result::Thresholds;
use super::window::LiftWindow;

/// What one episode's results say, for calibration and evaluation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpisodeScores {
    pub episode: u64,
    pub success: bool,
    /// The simulator's failure mode (evaluation only; calibration reads `success`).
    pub mode: String,
    pub steps: u64,
    /// Largest approach d_t (+∞ when a chunk moved away from p̂); −∞ when none was valid.
    pub approach_max: f32,
    pub grasp_max: f32,
    /// Smallest median lift over the episode's attention windows (the lift itself with a
    /// window of 1); +∞ when no window filled.
    pub lift_min: f32,
    /// Largest SAFE score; −∞ when none was valid.
    pub safe_max: f32,
    /// Steps with a score missing (not valid), for the record.
    pub incomplete: u64,
    /// The attention window the lift statistic is taken over (the sidecar's `lift_window`).
    pub lift_window: u32,
    #[serde(skip)]
    window: LiftWindow,
}

impl EpisodeScores {
    pub fn new(episode: u64, success: bool, mode: &str, lift_window: u32) -> EpisodeScores {
        EpisodeScores {
            episode,
            success,
            mode: mode.to_string(),
            steps: 0,
            approach_max: f32::NEG_INFINITY,
            grasp_max: f32::NEG_INFINITY,
            lift_min: f32::INFINITY,
            safe_max: f32::NEG_INFINITY,
            incomplete: 0,
            lift_window,
            window: LiftWindow::default(),
        }
    }

    /// Adds one step's result.
    pub fn add(&mut self, m: &MonitorHeader) {
        self.steps += 1;
        let need = Validity::DISTANCE | Validity::ATTENTION | Validity::SAFE;
        if m.valid & need != need {
            self.incomplete += 1;
        }
        if m.valid & Validity::DISTANCE != 0 {
            match Phase::try_from(m.phase) {
                Ok(Phase::Approach) => self.approach_max = self.approach_max.max(m.d_t),
                Ok(Phase::Grasp) => self.grasp_max = self.grasp_max.max(m.d_t),
                _ => {}
            }
        }
        if m.valid & Validity::ATTENTION != 0 {
            self.window.push(m.lift);
            if let Some(median) = self.window.median(self.lift_window as usize) {
                self.lift_min = self.lift_min.min(median);
            }
        }
        if m.valid & Validity::SAFE != 0 {
            self.safe_max = self.safe_max.max(m.safe_score);
        }
    }

    /// Which monitors would have triggered in this episode under `th`.
    pub fn alarms(&self, th: &Thresholds) -> Alarms {
        Alarms {
            probe: self.approach_max > th.probe_approach_m || self.grasp_max > th.probe_close_m,
            attention: self.lift_min < th.min_lift,
            safe: self.safe_max >= th.safe_alarm,
        }
    }
}

/// An episode's alarms by monitor.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Alarms {
    pub probe: bool,
    pub attention: bool,
    pub safe: bool,
}

impl Alarms {
    pub fn any(&self) -> bool {
        self.probe || self.attention || self.safe
    }
}

/// The split-conformal upper quantile of `values` at level `alpha`: the ⌈(n + 1)(1 − α)⌉-th
/// smallest; +∞ when that rank exceeds n (too few values for this α). NaN values are ignored.
pub fn conformal_upper(values: &[f32], alpha: f64) -> f32 {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| !x.is_nan()).collect();
    v.sort_by(f32::total_cmp);
    let n = v.len();
    let rank = ((n as f64 + 1.0) * (1.0 - alpha)).ceil() as usize;
    if rank == 0 || rank > n {
        return f32::INFINITY;
    }
    v[rank - 1]
}

/// The lower counterpart: the ⌈(n + 1)(1 − α)⌉-th largest; −∞ when too few values.
pub fn conformal_lower(values: &[f32], alpha: f64) -> f32 {
    let neg: Vec<f32> = values.iter().map(|x| -x).collect();
    -conformal_upper(&neg, alpha)
}

/// The statistics of the successful episodes of `calibration`, per monitor.
fn clean_stats(calibration: &[EpisodeScores]) -> [Vec<f32>; 4] {
    let clean: Vec<&EpisodeScores> = calibration.iter().filter(|e| e.success).collect();
    // −∞ (or +∞ for the lift) means the episode gave the monitor no valid step.
    let upper = |f: fn(&EpisodeScores) -> f32| -> Vec<f32> {
        clean
            .iter()
            .map(|e| f(e))
            .filter(|v| *v != f32::NEG_INFINITY)
            .collect()
    };
    let lift = clean
        .iter()
        .map(|e| e.lift_min)
        .filter(|v| *v != f32::INFINITY)
        .collect();
    [
        upper(|e| e.approach_max),
        upper(|e| e.grasp_max),
        lift,
        upper(|e| e.safe_max),
    ]
}

/// Thresholds with each monitor at level `each` on its own: the probe's share split between
/// its two statistics (approach, grasp). A monitor no episode scored never triggers. The
/// attention window is the one the episodes were reduced with.
pub fn thresholds_at(calibration: &[EpisodeScores], each: f64, version: u64) -> Thresholds {
    let [approach, grasp, lift, safe] = clean_stats(calibration);
    Thresholds {
        lift_window: calibration.first().map_or(1, |e| e.lift_window),
        version,
        probe_approach_m: conformal_upper(&approach, each / 2.0),
        probe_close_m: conformal_upper(&grasp, each / 2.0),
        min_lift: if lift.is_empty() {
            0.0
        } else {
            conformal_lower(&lift, each).max(0.0)
        },
        safe_alarm: conformal_upper(&safe, each),
    }
}

/// Thresholds from the successful episodes of `calibration` such that the combined episode
/// false-alarm rate is at most `alpha`: each of the `k` monitors in use gets `alpha / k`.
/// Returns them and the per-monitor level.
pub fn calibrate(calibration: &[EpisodeScores], alpha: f64, version: u64) -> (Thresholds, f64) {
    let [approach, grasp, lift, safe] = clean_stats(calibration);
    let used = [
        !approach.is_empty() || !grasp.is_empty(),
        !lift.is_empty(),
        !safe.is_empty(),
    ];
    let k = used.iter().filter(|u| **u).count().max(1) as f64;
    let each = alpha / k;
    (thresholds_at(calibration, each, version), each)
}

/// Detections of one group of episodes (a failure mode, or the clean ones).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Rate {
    pub episodes: u64,
    pub probe: Interval,
    pub attention: Interval,
    pub safe: Interval,
    pub any: Interval,
}

/// A proportion with its Wilson 95% interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Interval {
    pub hits: u64,
    pub rate: f64,
    pub low: f64,
    pub high: f64,
}

/// The Wilson score interval (z = 1.96) of `hits` out of `n`.
pub fn wilson(hits: u64, n: u64) -> Interval {
    if n == 0 {
        return Interval {
            hits,
            rate: f64::NAN,
            low: 0.0,
            high: 1.0,
        };
    }
    let (k, n) = (hits as f64, n as f64);
    let z = 1.96f64;
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    Interval {
        hits,
        rate: p,
        low: (centre - half).max(0.0),
        high: (centre + half).min(1.0),
    }
}

/// Detection (any alarm in the episode) per failure mode under `th`; the clean group is
/// mode `none`, whose rate is the false-alarm rate.
pub fn detection(episodes: &[EpisodeScores], th: &Thresholds) -> Vec<(String, Rate)> {
    let mut modes: Vec<String> = episodes.iter().map(|e| e.mode.clone()).collect();
    modes.sort();
    modes.dedup();
    modes
        .into_iter()
        .map(|mode| {
            let group: Vec<Alarms> = episodes
                .iter()
                .filter(|e| e.mode == mode)
                .map(|e| e.alarms(th))
                .collect();
            let n = group.len() as u64;
            let count = |f: fn(&Alarms) -> bool| group.iter().filter(|a| f(a)).count() as u64;
            let rate = Rate {
                episodes: n,
                probe: wilson(count(|a| a.probe), n),
                attention: wilson(count(|a| a.attention), n),
                safe: wilson(count(|a| a.safe), n),
                any: wilson(count(Alarms::any), n),
            };
            (mode, rate)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_conformal_quantile_is_the_right_order_statistic() {
        let v: Vec<f32> = (1..=19).map(|x| x as f32).collect();
        // n = 19, α = 0.1: rank ⌈20 · 0.9⌉ = 18.
        assert_eq!(conformal_upper(&v, 0.1), 18.0);
        assert_eq!(conformal_lower(&v, 0.1), 2.0);
        // Too few for α = 0.01: never trigger.
        assert_eq!(conformal_upper(&v, 0.01), f32::INFINITY);
        assert_eq!(conformal_lower(&v, 0.01), f32::NEG_INFINITY);
    }

    #[test]
    fn the_lift_statistic_is_the_smallest_window_median_over_valid_steps() {
        let step = |lift: f32, valid: bool| MonitorHeader {
            lift,
            valid: if valid { Validity::ATTENTION } else { 0 },
            ..Default::default()
        };
        let steps = [
            (5.0, true),
            (0.0, true),
            (f32::NAN, false),
            (5.0, true),
            (6.0, true),
        ];
        let reduce = |k| {
            let mut s = EpisodeScores::new(0, true, "none", k);
            for (lift, valid) in steps {
                s.add(&step(lift, valid));
            }
            s.lift_min
        };
        assert_eq!(reduce(1), 0.0, "one step's dip is the minimum");
        // Windows of 3 valid steps: [5 0 5] → 5, [0 5 6] → 5: the dip alone does not count.
        assert_eq!(reduce(3), 5.0);
        assert_eq!(reduce(5), f32::INFINITY, "no window filled");
    }

    #[test]
    fn wilson_intervals_cover_the_rate_and_stay_in_0_1() {
        let i = wilson(5, 100);
        assert!(i.low < 0.05 && 0.05 < i.high && i.low > 0.0, "{i:?}");
        let all = wilson(20, 20);
        assert_eq!(all.high, 1.0);
        assert!(all.low > 0.8 && all.low < 0.9, "{all:?}");
    }

    #[test]
    fn calibrated_thresholds_keep_clean_episodes_under_alpha() {
        let eps: Vec<EpisodeScores> = (0..400)
            .map(|e| {
                let mut s = EpisodeScores::new(e, true, "none", 1);
                let x = ((e * 7919) % 400) as f32 / 400.0;
                (s.approach_max, s.grasp_max, s.lift_min, s.safe_max) = (x, x, 1.0 + x, x);
                s
            })
            .collect();
        let (th, each) = calibrate(&eps, 0.06, 3);
        assert!((each - 0.02).abs() < 1e-12);
        let fa = eps.iter().filter(|e| e.alarms(&th).any()).count();
        assert!(fa as f64 <= 0.06 * 400.0, "{fa} false alarms: {th:?}");
        assert!(fa > 0, "{th:?}");
    }
}
