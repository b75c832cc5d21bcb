//! The calibration's plots, as [`Chart`]s: ROC curves of each trigger's episode statistic
//! (failed against clean held-out episodes), the SAFE score against time with the band and
//! the constant threshold, and per-phase histograms of each step-level trigger's score
//! (clean against failed calibration steps) with its threshold.

use super::conformal::roc_curve;
use super::evaluate::threshold;
use super::fit::Calibration;
use super::{Episode, Level, TRIGGERS};
use crate::offline::plot::{Chart, Series};

/// Every plot of a calibration, named for its file.
pub fn plots(
    cal: &Calibration,
    calibration: &[Episode],
    held_out: &[Episode],
) -> Vec<(String, Chart)> {
    // Nothing held out: the calibration episodes, in-sample, and the titles say so.
    let (shown, which) = if held_out.is_empty() {
        (calibration, "calibration, in-sample")
    } else {
        (held_out, "held out")
    };
    let mut out = vec![("roc".to_string(), roc(cal, shown, which))];
    if let Some(c) = safe_over_time(cal, shown, which) {
        out.push(("safe_over_time".into(), c));
    }
    for t in TRIGGERS.iter().filter(|t| t.level == Level::Step) {
        let tau = threshold(&cal.thresholds, t.key);
        let (clean, failed): (Vec<f32>, Vec<f32>) = (
            calibration
                .iter()
                .filter(|e| e.clean())
                .flat_map(|e| t.scores(e))
                .collect(),
            calibration
                .iter()
                .filter(|e| e.failed())
                .flat_map(|e| t.scores(e))
                .collect(),
        );
        if let Some(c) = histogram(t.key, &clean, &failed, tau) {
            out.push((format!("hist_{}", t.key), c));
        }
    }
    out
}

/// The ROC curve of `score` (higher = more alarming), failed against clean episodes; None when
/// either side has no score.
fn curve(
    name: &str,
    episodes: &[Episode],
    score: impl Fn(&Episode) -> Option<f32>,
    dashed: bool,
) -> Option<Series> {
    let side = |keep: fn(&Episode) -> bool| -> Vec<f32> {
        episodes
            .iter()
            .filter(|e| keep(e))
            .filter_map(&score)
            .collect()
    };
    let (pos, neg) = (side(Episode::failed), side(Episode::clean));
    (!pos.is_empty() && !neg.is_empty()).then(|| Series {
        name: name.to_string(),
        points: roc_curve(&pos, &neg),
        dashed,
    })
}

fn roc(cal: &Calibration, held_out: &[Episode], which: &str) -> Chart {
    let mut series: Vec<Series> = TRIGGERS
        .iter()
        .filter_map(|t| {
            let score = |e: &Episode| t.extreme(e).map(|x| if t.low_is_bad { -x } else { x });
            curve(t.key, held_out, score, false)
        })
        .collect();
    if let Some(b) = &cal.band {
        let ex = |e: &Episode| Some(b.band.excess(&e.safe_by_step())).filter(|x| x.is_finite());
        series.extend(curve("safe_band", held_out, ex, true));
    }
    series.push(Series {
        name: "chance".into(),
        points: vec![(0.0, 0.0), (1.0, 1.0)],
        dashed: true,
    });
    Chart {
        title: format!("ROC of each episode's most alarming score ({which}: failed vs clean)"),
        x_label: "false-positive rate".into(),
        y_label: "true-positive rate".into(),
        x_range: (0.0, 1.0),
        y_range: (0.0, 1.0),
        series,
    }
}

fn safe_over_time(cal: &Calibration, held_out: &[Episode], which: &str) -> Option<Chart> {
    let traj = |e: &Episode| -> Vec<(f64, f64)> {
        e.safe_by_step()
            .iter()
            .enumerate()
            .filter(|(_, s)| !s.is_nan())
            .map(|(t, s)| (t as f64, f64::from(*s)))
            .collect()
    };
    let mut series = Vec::new();
    for (label, pick) in [("clean", true), ("failed", false)] {
        for (i, e) in held_out
            .iter()
            .filter(|e| if pick { e.clean() } else { e.failed() })
            .filter(|e| e.steps.iter().any(|s| !s.safe.is_nan()))
            .take(3)
            .enumerate()
        {
            series.push(Series {
                name: format!("{label} {} ({})", i + 1, e.group),
                points: traj(e),
                dashed: false,
            });
        }
    }
    if series.is_empty() {
        return None;
    }
    let len = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .fold(1.0f64, f64::max);
    if let Some(b) = &cal.band {
        series.push(Series {
            name: format!("band (α {})", b.alpha),
            points: (0..=len as usize)
                .map(|t| (t as f64, f64::from(b.band.at(t))))
                .collect(),
            dashed: true,
        });
    }
    let c = f64::from(cal.thresholds.safe_alarm);
    if c.is_finite() && c < f64::from(f32::MAX) {
        series.push(Series {
            name: "constant τ".into(),
            points: vec![(0.0, c), (len, c)],
            dashed: true,
        });
    }
    let ymax = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1))
        .filter(|v| v.is_finite())
        .fold(1e-6f64, f64::max);
    Some(Chart {
        title: format!("SAFE score against time ({which} episodes)"),
        x_label: "step".into(),
        y_label: "SAFE score".into(),
        x_range: (0.0, len),
        y_range: (0.0, ymax * 1.05),
        series,
    })
}

fn histogram(key: &str, clean: &[f32], failed: &[f32], tau: f32) -> Option<Chart> {
    let finite = |v: &[f32]| {
        v.iter()
            .copied()
            .filter(|x| x.is_finite())
            .collect::<Vec<f32>>()
    };
    let (clean, failed) = (finite(clean), finite(failed));
    let all: Vec<f32> = clean.iter().chain(&failed).copied().collect();
    if all.is_empty() {
        return None;
    }
    let mut sorted = all.clone();
    sorted.sort_by(f32::total_cmp);
    // The range of the central 99 %, so one outlier does not flatten the plot.
    let lo = f64::from(sorted[sorted.len() / 200]);
    let hi = f64::from(sorted[(sorted.len() * 199 / 200).min(sorted.len() - 1)]).max(lo + 1e-9);
    const BINS: usize = 40;
    let width = (hi - lo) / BINS as f64;
    let density = |v: &[f32]| -> Vec<(f64, f64)> {
        let mut counts = [0u64; BINS];
        for &x in v {
            let b = ((f64::from(x) - lo) / width).floor();
            if b >= 0.0 && (b as usize) < BINS {
                counts[b as usize] += 1;
            }
        }
        let n = v.len().max(1) as f64;
        let mut pts = Vec::with_capacity(2 * BINS);
        for (i, c) in counts.iter().enumerate() {
            let y = *c as f64 / n;
            pts.push((lo + i as f64 * width, y));
            pts.push((lo + (i + 1) as f64 * width, y));
        }
        pts
    };
    let mut series = vec![Series {
        name: format!("clean ({} steps)", clean.len()),
        points: density(&clean),
        dashed: false,
    }];
    if !failed.is_empty() {
        series.push(Series {
            name: format!("failed ({} steps)", failed.len()),
            points: density(&failed),
            dashed: false,
        });
    }
    let ymax = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1))
        .fold(1e-6f64, f64::max);
    if tau.is_finite() && f64::from(tau) <= hi && f64::from(tau) >= lo {
        series.push(Series {
            name: format!("τ = {tau:.4}"),
            points: vec![(f64::from(tau), 0.0), (f64::from(tau), ymax)],
            dashed: true,
        });
    }
    Some(Chart {
        title: format!("{key}: eligible steps of the calibration episodes"),
        x_label: key.to_string(),
        y_label: "share of steps".into(),
        x_range: (lo, hi),
        y_range: (0.0, ymax * 1.05),
        series,
    })
}
