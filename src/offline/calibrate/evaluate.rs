//! Evaluation on held-out episodes: for every rule (a trigger at its threshold, the SAFE band,
//! all constant triggers together), both rates of docs/OFFLINE.md — the per-step rate over the
//! clean episodes' eligible steps and the per-episode alarm rate — then, per group (failure
//! mode), the share of episodes with an alarm (Wilson 95%) and the mean step of the first
//! alarm, and the ROC-AUC of each episode's most alarming score, failed against clean.

use std::collections::BTreeMap;

use serde::Serialize;

use super::conformal::{roc_auc, wilson, Band, Interval};
use super::{Episode, Trigger, TRIGGERS};
use crate::sidecar::result::Thresholds;

/// How one rule did on the held-out episodes.
#[derive(Clone, Debug, Serialize)]
pub struct RuleEval {
    pub rule: String,
    /// Mean over clean episodes (with an eligible step) of the fraction of steps that alarm.
    pub clean_step_rate: Option<f64>,
    /// Pooled over the clean episodes' eligible steps.
    pub clean_steps: Interval,
    /// Clean episodes with at least one alarm.
    pub clean_episodes: Interval,
    /// Per group: episodes with an alarm.
    pub groups: BTreeMap<String, GroupEval>,
    /// Failed episodes' most alarming score against clean ones'.
    pub roc_auc: Option<f64>,
}

/// A group's detections under one rule.
#[derive(Clone, Debug, Serialize)]
pub struct GroupEval {
    pub detected: Interval,
    /// Mean step index of the first alarm, over the detected episodes.
    pub mean_first_alarm_step: Option<f64>,
}

/// One episode under one rule: eligible steps, alarmed steps, the first alarm, the episode's
/// ranking score (higher = more alarming).
struct Judged {
    eligible: u64,
    alarmed: u64,
    first: Option<u64>,
    score: Option<f32>,
}

fn judge_trigger(t: &Trigger, th: f32, e: &Episode) -> Judged {
    let mut j = Judged {
        eligible: 0,
        alarmed: 0,
        first: None,
        score: t.extreme(e).map(|x| if t.low_is_bad { -x } else { x }),
    };
    for s in &e.steps {
        if let Some(x) = (t.score)(s) {
            j.eligible += 1;
            if t.alarms(x, th) {
                j.alarmed += 1;
                j.first.get_or_insert(s.step);
            }
        }
    }
    j
}

fn judge_band(b: &Band, e: &Episode) -> Judged {
    let scores = e.safe_by_step();
    let eligible = scores.iter().filter(|s| !s.is_nan()).count() as u64;
    let alarmed = scores
        .iter()
        .enumerate()
        .filter(|(t, s)| **s > b.at(*t))
        .count() as u64;
    Judged {
        eligible,
        alarmed,
        first: b.first_crossing(&scores).map(|t| t as u64),
        score: (eligible > 0).then(|| b.excess(&scores)),
    }
}

/// Every trigger together, as the sidecar runs `th` (the SAFE band when it holds one): a step
/// alarms when any trigger does.
fn judge_any(th: &Thresholds, e: &Episode) -> Judged {
    let mut j = Judged {
        eligible: e.steps.len() as u64,
        alarmed: 0,
        first: None,
        score: None,
    };
    for s in &e.steps {
        let hit = TRIGGERS.iter().any(|t| {
            let tau = match t.key {
                "safe_alarm" => th.safe_limit(s.step),
                key => threshold(th, key),
            };
            (t.score)(s).is_some_and(|x| t.alarms(x, tau))
        });
        if hit {
            j.alarmed += 1;
            j.first.get_or_insert(s.step);
        }
    }
    j.score = Some(if j.alarmed > 0 { 1.0 } else { 0.0 });
    j
}

/// The threshold `key` names in `th`.
pub fn threshold(th: &Thresholds, key: &str) -> f32 {
    match key {
        "probe_approach_m" => th.probe_approach_m,
        "probe_close_m" => th.probe_close_m,
        "min_lift" => th.min_lift,
        "safe_alarm" => th.safe_alarm,
        _ => f32::NAN,
    }
}

fn summarise(rule: String, eval: &[Episode], judged: &[Judged]) -> RuleEval {
    let (mut rates, mut steps, mut step_hits, mut eps, mut ep_hits) = (Vec::new(), 0, 0, 0, 0);
    let mut groups: BTreeMap<String, (u64, u64, Vec<u64>)> = BTreeMap::new();
    let (mut pos, mut neg) = (Vec::new(), Vec::new());
    for (e, j) in eval.iter().zip(judged) {
        if e.clean() {
            if j.eligible > 0 {
                rates.push(j.alarmed as f64 / j.eligible as f64);
            }
            steps += j.eligible;
            step_hits += j.alarmed;
            eps += 1;
            ep_hits += u64::from(j.alarmed > 0);
        }
        let g = groups.entry(e.group.clone()).or_default();
        g.0 += 1;
        if let Some(f) = j.first {
            g.1 += 1;
            g.2.push(f);
        }
        match (j.score, e.clean(), e.failed()) {
            (Some(s), true, _) => neg.push(s),
            (Some(s), _, true) => pos.push(s),
            _ => {}
        }
    }
    RuleEval {
        rule,
        clean_step_rate: (!rates.is_empty())
            .then(|| rates.iter().sum::<f64>() / rates.len() as f64),
        clean_steps: wilson(step_hits, steps),
        clean_episodes: wilson(ep_hits, eps),
        groups: groups
            .into_iter()
            .map(|(g, (n, k, firsts))| {
                let mean = (!firsts.is_empty())
                    .then(|| firsts.iter().sum::<u64>() as f64 / firsts.len() as f64);
                (
                    g,
                    GroupEval {
                        detected: wilson(k, n),
                        mean_first_alarm_step: mean,
                    },
                )
            })
            .collect(),
        roc_auc: roc_auc(&pos, &neg),
    }
}

/// Every rule on `eval`: each trigger at its constant threshold in `th`, the band when there
/// is one, and all triggers together as the sidecar runs `th` (`any`: the live verdict).
pub fn evaluate(eval: &[Episode], th: &Thresholds, band: Option<&Band>) -> Vec<RuleEval> {
    let mut out: Vec<RuleEval> = TRIGGERS
        .iter()
        .map(|t| {
            let tau = threshold(th, t.key);
            let judged: Vec<Judged> = eval.iter().map(|e| judge_trigger(t, tau, e)).collect();
            summarise(t.key.to_string(), eval, &judged)
        })
        .collect();
    if let Some(b) = band {
        let judged: Vec<Judged> = eval.iter().map(|e| judge_band(b, e)).collect();
        out.push(summarise("safe_band".into(), eval, &judged));
    }
    let judged: Vec<Judged> = eval.iter().map(|e| judge_any(th, e)).collect();
    out.push(summarise("any".into(), eval, &judged));
    out
}
