//! Conformal kernels: plain functions over calibration scores that return a threshold and
//! the guarantee it carries, with no knowledge of monitors or logs.
//!
//! Every test is a strict exceedance (`x > τ` alarms; for low-is-bad scores, `x < τ`), so a
//! saturated score tied at the threshold never alarms more than the level allows.
//! - [`split_upper`]: split conformal on one score per exchangeable unit (an episode's
//!   maximum): with n scores, τ is the k-th smallest, k = ⌈(1 − α)(n + 1)⌉, and a new unit
//!   exceeds it with probability at most α, on average over calibration sets (Vovk et al.;
//!   Angelopoulos & Bates' tutorial, §1). k > n is [`TooFew`], never a silent +∞.
//! - [`risk_upper`]: conformal risk control (Angelopoulos, Bates, Fisch, Lei, Schuster,
//!   *Conformal Risk Control*, ICLR 2024) with the loss "fraction of the unit's steps above τ":
//!   the expected per-step alarm rate of a new episode is at most α — what a step-level
//!   trigger needs, since steps within an episode are not exchangeable but episodes are.
//!   With one step per episode it is split conformal.
//! - [`miss_upper`]: the same control of the other error: the largest τ at which a new
//!   failed unit's score stays at or below τ (is missed) with probability at most β.
//! - [`fit_band`]: a one-sided functional band μ(t) + h·σ(t) (Diquigiovanni, Fontana &
//!   Vantini, *The importance of being a band*, 2022; SAFE's functional CP): shape (mean and
//!   standard deviation per step) from one split of the clean units, width h by split
//!   conformal on the other split's largest standardised excess, alarm at the first crossing.

/// Why a threshold cannot be had.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConformalError {
    /// Too few calibration units for the level.
    #[error("{have} calibration units at level {alpha}: need at least {need}")]
    TooFew {
        have: usize,
        need: usize,
        alpha: f64,
    },
    /// The level is not in (0, 1).
    #[error("level {0} must be strictly between 0 and 1")]
    Level(f64),
}

/// Tolerance for the rounding of (1 − α)(n + 1): 0.9 · 20 must be rank 18, not 19.
const EPS: f64 = 1e-9;

fn check(alpha: f64) -> Result<(), ConformalError> {
    if alpha > 0.0 && alpha < 1.0 {
        Ok(())
    } else {
        Err(ConformalError::Level(alpha))
    }
}

/// The fewest calibration units at which level `alpha` has a finite threshold:
/// ⌈(1 − α)(n + 1)⌉ ≤ n ⇔ n ≥ 1/α − 1 (the same count for risk control, whose loss is in [0, 1]).
pub fn needed(alpha: f64) -> usize {
    let mut n = ((1.0 / alpha - 1.0 - 1.0).floor().max(0.0)) as usize;
    while (1.0 - alpha) * (n as f64 + 1.0) - EPS > n as f64 {
        n += 1;
    }
    n
}

/// The split-conformal rank k = ⌈(1 − α)(n + 1)⌉ for n units.
pub fn rank(n: usize, alpha: f64) -> Result<usize, ConformalError> {
    check(alpha)?;
    let k = ((1.0 - alpha) * (n as f64 + 1.0) - EPS).ceil().max(1.0) as usize;
    if k > n {
        return Err(ConformalError::TooFew {
            have: n,
            need: needed(alpha),
            alpha,
        });
    }
    Ok(k)
}

/// The split-conformal threshold of `scores` (one per unit; NaN ignored) at level `alpha`: the
/// k-th smallest. A new exchangeable unit's score is `> τ` with probability at most α.
pub fn split_upper(scores: &[f32], alpha: f64) -> Result<f32, ConformalError> {
    let mut v: Vec<f32> = scores.iter().copied().filter(|x| !x.is_nan()).collect();
    let k = rank(v.len(), alpha)?;
    v.sort_by(f32::total_cmp);
    Ok(v[k - 1])
}

/// The low-is-bad counterpart: a new unit's score is `< τ` with probability at most α.
pub fn split_lower(scores: &[f32], alpha: f64) -> Result<f32, ConformalError> {
    let neg: Vec<f32> = scores.iter().map(|x| -x).collect();
    split_upper(&neg, alpha).map(|t| -t)
}

/// Conformal risk control of the per-step alarm rate: `units` holds each calibration unit's
/// step scores (NaN steps ignored; units with none are left out, so the guarantee is for
/// units with at least one step). Returns the smallest τ with
/// (Σᵢ Lᵢ(τ) + 1) / (n + 1) ≤ α, Lᵢ(τ) the fraction of unit i's steps `> τ`; then
/// E[L_new(τ)] ≤ α, and ≥ α − 2/(n + 1) when scores have no ties (the paper's Theorem 2).
pub fn risk_upper(units: &[Vec<f32>], alpha: f64) -> Result<f32, ConformalError> {
    check(alpha)?;
    let mut steps: Vec<(f32, f64)> = Vec::new();
    let mut n = 0usize;
    for u in units {
        let finite = u.iter().filter(|x| !x.is_nan()).count();
        if finite == 0 {
            continue;
        }
        n += 1;
        let w = 1.0 / finite as f64;
        steps.extend(u.iter().filter(|x| !x.is_nan()).map(|&x| (x, w)));
    }
    let budget = alpha * (n as f64 + 1.0) - 1.0;
    if budget < -EPS || n == 0 {
        return Err(ConformalError::TooFew {
            have: n,
            need: needed(alpha),
            alpha,
        });
    }
    // Descending; the loss at τ = v is the weight of the scores strictly above v.
    steps.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut above, mut best, mut i) = (0.0f64, steps[0].0, 0);
    while i < steps.len() {
        let v = steps[i].0;
        if above > budget + EPS {
            break;
        }
        best = v;
        while i < steps.len() && steps[i].0 == v {
            above += steps[i].1;
            i += 1;
        }
    }
    Ok(best)
}

/// The low-is-bad counterpart of [`risk_upper`]: the rate of steps `< τ` is controlled.
pub fn risk_lower(units: &[Vec<f32>], alpha: f64) -> Result<f32, ConformalError> {
    let neg: Vec<Vec<f32>> = units
        .iter()
        .map(|u| u.iter().map(|x| -x).collect())
        .collect();
    risk_upper(&neg, alpha).map(|t| -t)
}

/// Miss control on failed units: the largest τ such that a new failed unit's score is `≤ τ`
/// (no alarm) with probability at most β — the largest τ with (#{sᵢ ≤ τ} + 1)/(n + 1) ≤ β.
/// Any threshold at or below it keeps the miss rate under β. +∞ when every unit may be missed.
pub fn miss_upper(failed: &[f32], beta: f64) -> Result<f32, ConformalError> {
    check(beta)?;
    let mut v: Vec<f32> = failed.iter().copied().filter(|x| !x.is_nan()).collect();
    let budget = beta * (v.len() as f64 + 1.0) - 1.0;
    if budget < -EPS {
        return Err(ConformalError::TooFew {
            have: v.len(),
            need: needed(beta),
            alpha: beta,
        });
    }
    v.sort_by(f32::total_cmp);
    let allowed = (budget + EPS).floor() as usize;
    Ok(match v.get(allowed) {
        Some(&x) => x.next_down(),
        None => f32::INFINITY,
    })
}

/// The low-is-bad counterpart of [`miss_upper`]: the smallest τ at which a failed unit's
/// score is `≥ τ` (no alarm, the alarm being `< τ`) with probability at most β.
pub fn miss_lower(failed: &[f32], beta: f64) -> Result<f32, ConformalError> {
    let neg: Vec<f32> = failed.iter().map(|x| -x).collect();
    miss_upper(&neg, beta).map(|t| -t)
}

/// A one-sided time-varying band: alarm at the first step t with s(t) > `upper[min(t, L − 1)]`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Band {
    /// μ(t): the shape split's mean score per step.
    pub mean: Vec<f32>,
    /// σ(t): the shape split's standard deviation per step (+ a floor, so σ > 0).
    pub modulation: Vec<f32>,
    /// h: the width split's conformal quantile of maxₜ (s(t) − μ(t)) / σ(t).
    pub width: f32,
    /// μ(t) + h·σ(t).
    pub upper: Vec<f32>,
}

/// σ's floor: a step where every shape episode scored the same still gets a band.
const MODULATION_FLOOR: f32 = 1e-6;

impl Band {
    /// The band at step `t` (its last value past its end).
    pub fn at(&self, t: usize) -> f32 {
        self.upper[t.min(self.upper.len() - 1)]
    }

    /// The first step of `scores` (a unit's scores by step, NaN for a step without one)
    /// that crosses the band.
    pub fn first_crossing(&self, scores: &[f32]) -> Option<usize> {
        scores
            .iter()
            .enumerate()
            .find(|&(t, s)| *s > self.at(t))
            .map(|(t, _)| t)
    }

    /// A unit's largest standardised excess over the mean (−∞ with no scored step).
    pub fn excess(&self, scores: &[f32]) -> f32 {
        let last = self.mean.len() - 1;
        scores
            .iter()
            .enumerate()
            .filter(|(_, s)| !s.is_nan())
            .map(|(t, s)| (s - self.mean[t.min(last)]) / self.modulation[t.min(last)])
            .fold(f32::NEG_INFINITY, f32::max)
    }
}

/// Fits a band at level `alpha` on clean units: `shape` sets μ and σ (each unit carried past its
/// end at its last score, as an accumulated score stays), `width` sets h by [`split_upper`]. A
/// new clean unit crosses it anywhere with probability at most α.
pub fn fit_band(
    shape: &[Vec<f32>],
    width: &[Vec<f32>],
    alpha: f64,
) -> Result<Band, ConformalError> {
    check(alpha)?;
    let shape: Vec<Vec<f32>> = shape
        .iter()
        .map(|u| carry(u))
        .filter(|u| !u.is_empty())
        .collect();
    if shape.len() < 2 {
        return Err(ConformalError::TooFew {
            have: shape.len(),
            need: 2,
            alpha,
        });
    }
    let len = shape.iter().map(Vec::len).max().unwrap_or(0);
    let at = |u: &Vec<f32>, t: usize| f64::from(u[t.min(u.len() - 1)]);
    let n = shape.len() as f64;
    let (mut mean, mut modulation) = (Vec::with_capacity(len), Vec::with_capacity(len));
    for t in 0..len {
        let m = shape.iter().map(|u| at(u, t)).sum::<f64>() / n;
        let var = shape.iter().map(|u| (at(u, t) - m).powi(2)).sum::<f64>() / (n - 1.0);
        mean.push(m as f32);
        modulation.push((var.sqrt() as f32).max(MODULATION_FLOOR));
    }
    let mut band = Band {
        mean,
        modulation,
        width: 0.0,
        upper: Vec::new(),
    };
    let excess: Vec<f32> = width
        .iter()
        .map(|u| band.excess(u))
        .filter(|h| *h != f32::NEG_INFINITY)
        .collect();
    band.width = split_upper(&excess, alpha)?;
    band.upper = band
        .mean
        .iter()
        .zip(&band.modulation)
        .map(|(m, s)| m + band.width * s)
        .collect();
    Ok(band)
}

/// A unit's scores with each NaN step replaced by the last score before it (leading NaNs
/// dropped by starting at the first score).
fn carry(u: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(u.len());
    let mut last = None;
    for &s in u {
        if !s.is_nan() {
            last = Some(s);
        }
        if let Some(l) = last {
            out.push(l);
        } else {
            out.push(f32::NAN);
        }
    }
    match out.iter().position(|s| !s.is_nan()) {
        Some(first) => {
            let v = out[first];
            out[..first].fill(v);
            out
        }
        None => Vec::new(),
    }
}

/// A proportion with its Wilson 95% interval.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Interval {
    pub hits: u64,
    pub n: u64,
    pub rate: f64,
    pub low: f64,
    pub high: f64,
}

/// The Wilson score interval (z = 1.96) of `hits` out of `n`.
pub fn wilson(hits: u64, n: u64) -> Interval {
    if n == 0 {
        return Interval {
            hits,
            n,
            rate: f64::NAN,
            low: 0.0,
            high: 1.0,
        };
    }
    let (k, nf) = (hits as f64, n as f64);
    let z = 1.96f64;
    let p = k / nf;
    let denom = 1.0 + z * z / nf;
    let centre = (p + z * z / (2.0 * nf)) / denom;
    let half = z * (p * (1.0 - p) / nf + z * z / (4.0 * nf * nf)).sqrt() / denom;
    Interval {
        hits,
        n,
        rate: p,
        low: (centre - half).max(0.0),
        high: (centre + half).min(1.0),
    }
}

/// ROC-AUC of `positive` against `negative` scores (higher = more positive): the probability
/// that a random positive outranks a random negative, ties counting half (Mann–Whitney). None
/// when either side is empty.
pub fn roc_auc(positive: &[f32], negative: &[f32]) -> Option<f64> {
    if positive.is_empty() || negative.is_empty() {
        return None;
    }
    let mut all: Vec<(f32, bool)> = positive
        .iter()
        .map(|&s| (s, true))
        .chain(negative.iter().map(|&s| (s, false)))
        .collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Mid-ranks over ties; the positive rank sum gives U.
    let (mut i, mut rank_sum) = (0usize, 0f64);
    while i < all.len() {
        let mut j = i;
        while j < all.len() && all[j].0.total_cmp(&all[i].0).is_eq() {
            j += 1;
        }
        let mid = (i + j + 1) as f64 / 2.0;
        rank_sum += mid * all[i..j].iter().filter(|x| x.1).count() as f64;
        i = j;
    }
    let (p, n) = (positive.len() as f64, negative.len() as f64);
    Some((rank_sum - p * (p + 1.0) / 2.0) / (p * n))
}

/// The ROC curve's points (false-positive rate, true-positive rate), one per distinct
/// threshold, from (0, 0) to (1, 1).
pub fn roc_curve(positive: &[f32], negative: &[f32]) -> Vec<(f64, f64)> {
    let mut cuts: Vec<f32> = positive.iter().chain(negative).copied().collect();
    cuts.sort_by(|a, b| b.total_cmp(a));
    cuts.dedup();
    let rate = |v: &[f32], t: f32| v.iter().filter(|s| **s >= t).count() as f64 / v.len() as f64;
    let mut out = vec![(0.0, 0.0)];
    out.extend(cuts.iter().map(|&t| (rate(negative, t), rate(positive, t))));
    out.push((1.0, 1.0));
    out
}

#[cfg(test)]
mod tests;
