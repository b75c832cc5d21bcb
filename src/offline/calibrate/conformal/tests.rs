//! The kernels on hand-computed cases, and their guarantees on synthetic scores of known
//! distributions: over many calibration draws, the held-out rate averages inside
//! [α − 1/(n + 1), α] (risk control: α − 2/(n + 1)) up to a Monte Carlo tolerance of four
//! standard errors.

use super::*;
use crate::sim::world::Rng;

/// Draws of known distributions from the simulator's seeded SplitMix64 stream, so a failure
/// reproduces.
trait Draws {
    fn exponential(&mut self) -> f64;
    fn gaussian(&mut self) -> f64;
}

impl Draws for Rng {
    fn exponential(&mut self) -> f64 {
        -(1.0 - self.uniform_f64()).ln()
    }
    fn gaussian(&mut self) -> f64 {
        let (u, v) = (1.0 - self.uniform_f64(), self.uniform_f64());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// Mean and standard error of `xs`.
fn mean_se(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, (var / n).sqrt())
}

fn assert_within(what: &str, xs: &[f64], low: f64, high: f64) {
    let (m, se) = mean_se(xs);
    assert!(
        m <= high + 4.0 * se && m >= low - 4.0 * se,
        "{what}: mean {m:.4} ± {se:.4} outside [{low:.4}, {high:.4}]"
    );
}

#[test]
fn the_rank_is_the_right_order_statistic_and_too_few_is_an_error() {
    let v: Vec<f32> = (1..=19).map(|x| x as f32).collect();
    // n = 19, α = 0.1: k = ⌈20 · 0.9⌉ = 18 (not 19, which 0.9 · 20 in floating point suggests).
    assert_eq!(rank(19, 0.1), Ok(18));
    assert_eq!(split_upper(&v, 0.1), Ok(18.0));
    assert_eq!(split_lower(&v, 0.1), Ok(2.0));
    assert_eq!(
        split_upper(&v, 0.01),
        Err(ConformalError::TooFew {
            have: 19,
            need: 99,
            alpha: 0.01
        })
    );
    assert_eq!(needed(0.1), 9);
    assert_eq!(needed(0.05), 19);
    // The probe's two statistics at α/6 of 5 %.
    assert_eq!(needed(0.05 / 6.0), 119);
    for alpha in [0.3, 0.1, 0.05, 0.01, 0.05 / 6.0] {
        let n = needed(alpha);
        assert!(
            rank(n, alpha).is_ok() && rank(n - 1, alpha).is_err(),
            "{alpha}"
        );
    }
    assert_eq!(split_upper(&v, 1.0), Err(ConformalError::Level(1.0)));
    assert_eq!(split_upper(&v, 0.0), Err(ConformalError::Level(0.0)));
    let msg = split_upper(&v, 0.01).unwrap_err().to_string();
    assert!(msg.contains("need at least 99"), "{msg}");
}

#[test]
fn ties_at_the_threshold_do_not_alarm() {
    // A saturated score: most clean episodes at 1.0. With `≥` every one would alarm.
    let v = [0.2f32, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
    let t = split_upper(&v, 0.2).expect("threshold");
    assert_eq!(t, 1.0);
    assert_eq!(v.iter().filter(|s| **s > t).count(), 0);
}

#[test]
fn risk_control_on_hand_computed_units() {
    // Four units; α = 0.5: budget α(n + 1) − 1 = 1.5 units' worth of step fractions.
    let units = vec![
        vec![1.0f32, 2.0],        // weights ½
        vec![3.0],                // weight 1
        vec![4.0, 5.0, 6.0, 7.0], // weights ¼
        vec![f32::NAN],           // no scored step: left out (n = 3, budget 1.0)
    ];
    // n = 3 → budget 0.5 · 4 − 1 = 1. Above τ = 4: 5, 6, 7 → ¾ ≤ 1; above τ = 3: + ¼ = 1 ≤ 1;
    // above τ = 2: + 1 = 2 > 1. So τ = 3.
    assert_eq!(risk_upper(&units, 0.5), Ok(3.0));
    // The low side on the same units alarms below τ: negate and compare.
    let neg: Vec<Vec<f32>> = units
        .iter()
        .map(|u| u.iter().map(|x| -x).collect())
        .collect();
    assert_eq!(risk_lower(&neg, 0.5), Ok(-3.0));
    // One step per unit: risk control is split conformal.
    let one: Vec<Vec<f32>> = (1..=19).map(|x| vec![x as f32]).collect();
    let flat: Vec<f32> = (1..=19).map(|x| x as f32).collect();
    assert_eq!(risk_upper(&one, 0.1), split_upper(&flat, 0.1));
    assert!(matches!(
        risk_upper(&one[..5], 0.1),
        Err(ConformalError::TooFew {
            have: 5,
            need: 9,
            ..
        })
    ));
}

#[test]
fn miss_control_on_hand_computed_units() {
    let failed: Vec<f32> = (1..=19).map(|x| x as f32).collect();
    // β = 0.1: budget 0.1 · 20 − 1 = 1 unit may sit at or below τ: τ just below the 2nd smallest.
    let t = miss_upper(&failed, 0.1).expect("threshold");
    assert!((1.0..2.0).contains(&t), "{t}");
    assert_eq!(failed.iter().filter(|s| **s <= t).count(), 1);
    let t = miss_lower(&failed, 0.1).expect("threshold");
    assert!(t > 18.0 && t <= 19.0, "{t}");
    assert!(miss_upper(&failed[..5], 0.1).is_err());
}

#[test]
fn split_conformal_holds_its_level_over_calibration_draws() {
    let mut rng = Rng::from_seed(7);
    // Sizes where ⌈(1 − α)(n + 1)⌉ differs from ⌈(1 − α)n⌉: dropping the finite-sample
    // correction (as SAFE's code does) would show.
    for (n, alpha) in [(30usize, 0.1), (50, 0.05), (199, 0.05)] {
        // Exponential scores: the held-out rate of a threshold τ is exactly e^(−τ).
        let rates: Vec<f64> = (0..4000)
            .map(|_| {
                let cal: Vec<f32> = (0..n).map(|_| rng.exponential() as f32).collect();
                let t = split_upper(&cal, alpha).expect("threshold");
                (-f64::from(t)).exp()
            })
            .collect();
        assert_within(
            &format!("split n {n} α {alpha}"),
            &rates,
            alpha - 1.0 / (n as f64 + 1.0),
            alpha,
        );
    }
}

/// An episode of `len` correlated steps: an episode offset plus step noise, so steps within an
/// episode are not exchangeable with those of others.
fn episode(rng: &mut Rng) -> Vec<f32> {
    let len = 5 + (rng.next_u64() % 40) as usize;
    let offset = rng.gaussian();
    (0..len)
        .map(|_| (offset + 0.5 * rng.gaussian()) as f32)
        .collect()
}

#[test]
fn risk_control_holds_the_per_step_rate_of_correlated_episodes() {
    let mut rng = Rng::from_seed(11);
    let (n, alpha) = (59usize, 0.1);
    let rates: Vec<f64> = (0..1500)
        .map(|_| {
            let cal: Vec<Vec<f32>> = (0..n).map(|_| episode(&mut rng)).collect();
            let t = risk_upper(&cal, alpha).expect("threshold");
            // The held-out loss of this τ: the mean over fresh episodes of their fraction above.
            let fresh: Vec<f64> = (0..40)
                .map(|_| {
                    let e = episode(&mut rng);
                    e.iter().filter(|s| **s > t).count() as f64 / e.len() as f64
                })
                .collect();
            fresh.iter().sum::<f64>() / fresh.len() as f64
        })
        .collect();
    assert_within(
        "risk control",
        &rates,
        alpha - 2.0 / (n as f64 + 1.0),
        alpha,
    );
    // Pooling the steps as if exchangeable and taking the step quantile is not the same τ:
    // the guarantee is over episodes, which is what this kernel counts.
}

#[test]
fn miss_control_holds_its_level_over_calibration_draws() {
    let mut rng = Rng::from_seed(13);
    let (n, beta) = (49usize, 0.1);
    let rates: Vec<f64> = (0..4000)
        .map(|_| {
            let failed: Vec<f32> = (0..n).map(|_| rng.exponential() as f32).collect();
            let t = miss_upper(&failed, beta).expect("threshold");
            // P(X ≤ τ) for an exponential.
            1.0 - (-f64::from(t)).exp()
        })
        .collect();
    assert_within("miss control", &rates, beta - 1.0 / (n as f64 + 1.0), beta);
}

/// An accumulated score: a random walk with positive drift, as a summed or streamed head gives.
fn trajectory(rng: &mut Rng) -> Vec<f32> {
    let len = 20 + (rng.next_u64() % 30) as usize;
    let mut s = 0.0f64;
    (0..len)
        .map(|_| {
            s += 0.05 + 0.1 * rng.gaussian().abs();
            s as f32
        })
        .collect()
}

#[test]
fn the_functional_band_holds_its_level_over_calibration_draws() {
    let mut rng = Rng::from_seed(17);
    let (n_shape, n_width, alpha) = (30usize, 30usize, 0.1);
    let rates: Vec<f64> = (0..600)
        .map(|_| {
            let shape: Vec<Vec<f32>> = (0..n_shape).map(|_| trajectory(&mut rng)).collect();
            let width: Vec<Vec<f32>> = (0..n_width).map(|_| trajectory(&mut rng)).collect();
            let band = fit_band(&shape, &width, alpha).expect("band");
            let crossed = (0..60)
                .filter(|_| band.first_crossing(&trajectory(&mut rng)).is_some())
                .count();
            crossed as f64 / 60.0
        })
        .collect();
    assert_within(
        "functional band",
        &rates,
        alpha - 1.0 / (n_width as f64 + 1.0),
        alpha,
    );
}

#[test]
fn the_band_follows_the_mean_and_alarms_at_the_first_crossing() {
    let shape = vec![vec![0.0f32, 1.0, 2.0], vec![0.0, 3.0, 4.0], vec![0.0]];
    let width: Vec<Vec<f32>> = (0..9).map(|i| vec![0.0, 2.0 + 0.1 * i as f32]).collect();
    let band = fit_band(&shape, &width, 0.1).expect("band");
    // The third unit is carried at 0.0: μ = (0, 4/3, 2).
    assert!((band.mean[1] - 4.0 / 3.0).abs() < 1e-6, "{band:?}");
    assert!((band.mean[2] - 2.0).abs() < 1e-6, "{band:?}");
    // Step 0: every shape unit at 0, σ at its floor: the band sits on the mean there.
    assert!(band.upper[0] < 1e-3, "{band:?}");
    assert_eq!(band.first_crossing(&[0.5, 0.0, 0.0]), Some(0));
    assert_eq!(band.first_crossing(&[0.0, 0.0, 0.0, 0.0]), None);
    // Past the band's end its last value holds.
    assert_eq!(band.at(10), band.upper[2]);
    assert!(fit_band(&shape[..1], &width, 0.1).is_err());
}

#[test]
fn the_union_bound_holds_the_joint_rate_of_dependent_monitors() {
    // Three monitors on the same units, their scores correlated; each at α/3.
    let mut rng = Rng::from_seed(19);
    let (n, alpha) = (119usize, 0.09);
    let draw = |rng: &mut Rng| {
        let common = rng.gaussian();
        [
            (common + rng.gaussian()) as f32,
            (0.5 * common + rng.gaussian()) as f32,
            rng.exponential() as f32,
        ]
    };
    let rates: Vec<f64> = (0..800)
        .map(|_| {
            let cal: Vec<[f32; 3]> = (0..n).map(|_| draw(&mut rng)).collect();
            let t: Vec<f32> = (0..3)
                .map(|m| {
                    let s: Vec<f32> = cal.iter().map(|c| c[m]).collect();
                    split_upper(&s, alpha / 3.0).expect("threshold")
                })
                .collect();
            let hits = (0..100)
                .filter(|_| {
                    let x = draw(&mut rng);
                    (0..3).any(|m| x[m] > t[m])
                })
                .count();
            hits as f64 / 100.0
        })
        .collect();
    let (m, se) = mean_se(&rates);
    assert!(
        m <= alpha + 4.0 * se,
        "joint {m:.4} ± {se:.4} above α {alpha}"
    );
    assert!(
        m > alpha / 3.0,
        "joint {m:.4}: each monitor alone would reach α/3"
    );
}

#[test]
fn roc_auc_counts_pairs_and_ties() {
    assert_eq!(roc_auc(&[3.0, 4.0], &[1.0, 2.0]), Some(1.0));
    assert_eq!(roc_auc(&[1.0, 2.0], &[3.0, 4.0]), Some(0.0));
    assert_eq!(roc_auc(&[1.0], &[1.0]), Some(0.5));
    // Of the 4 pairs one is won and one tied.
    assert_eq!(roc_auc(&[2.0, 0.5], &[1.0, 2.0]), Some(0.375));
    assert_eq!(roc_auc(&[], &[1.0]), None);
    let c = roc_curve(&[3.0, 4.0], &[1.0, 2.0]);
    assert_eq!(c.first(), Some(&(0.0, 0.0)));
    assert_eq!(c.last(), Some(&(1.0, 1.0)));
    assert!(c.contains(&(0.0, 1.0)), "{c:?}");
}

#[test]
fn wilson_intervals_cover_the_rate_and_stay_in_0_1() {
    let i = wilson(5, 100);
    assert!(i.low < 0.05 && 0.05 < i.high && i.low > 0.0, "{i:?}");
    let all = wilson(20, 20);
    assert_eq!(all.high, 1.0);
    assert!(all.low > 0.8 && all.low < 0.9, "{all:?}");
}
