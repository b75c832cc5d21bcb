//! The cost account of docs/ROUTER.md §4, in units of one VLA forward pass.
//!
//! Modelled, from configured stage costs (defaults: the paper's Table 2) and the counted
//! frequencies: p_trigger is the share of steps whose first attempt triggered (r_t,
//! docs/ROUTER.md §2); p_i the share of the steps reaching stage i that it resolved (resolved
//! exactly as the stage defines it); the repeat stage costs C_repeat × the mean number of re-runs
//! it made per step that reached it. Beside p_trigger the report gives p_purified, the share of
//! steps that entered the hierarchy: it differs when untriggered steps are uncertain (a missing
//! result goes to the hierarchy without r_t) or triggered ones resolve at the check (a mild speed
//! repair), and E[C] with p_purified is what the steps themselves paid.
//! - single strategy S: always-on = 1 + C_S, adaptive = 1 + C_check + p_trigger · C_S,
//!   saving = 1 − adaptive / always-on;
//! - hierarchy: E[C] = 1 + C_check + p_trigger · (C1 + (1−p1)(C2 + (1−p2) C3)) over the
//!   enabled stages in order, with its standard error by the delta method over the binomial
//!   (and re-run count) sampling errors of the estimates.
//!
//! Measured, from the injected clock: each stage's time as the decision trail records it,
//! expressed in forward passes by the configured forward time or, without one, by the base
//! VLA's own forward pass as every step times it — from its observation's capture to its first
//! chunk's arrival (a unit independent of the stages it measures, unlike a re-run's time).
//!
//! Beside the saving, the missed-risk rate: of the steps ground truth calls risky, the share
//! that did not trigger (a monitor that misses saves compute dishonestly); and, named apart,
//! the share the router judged `safe` at its check.
//!
//! Data flow: the router calls [`CostAccount::record`] once per decided step (the returned
//! [`StepCost`] goes into the decision) and [`CostAccount::truth`] per ground-truth label;
//! [`CostAccount::report`] renders the JSON report. Recording allocates nothing.

use serde::Serialize;

use super::config::{Hierarchy, StageCosts};

/// Purification stages in hierarchy order; the index into per-stage arrays.
pub const REPEAT: usize = 0;
pub const FALLBACK: usize = 1;
pub const STRONG: usize = 2;
const NAMES: [&str; 3] = ["repeat", "fallback", "strong"];

/// One step as the account needs it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepSummary {
    pub episode: u64,
    pub step: u64,
    /// r_t of the first attempt.
    pub triggered: bool,
    /// The first attempt was not judged `safe`.
    pub flagged: bool,
    /// The step entered the hierarchy.
    pub purified: bool,
    /// Time of the check stage, ns.
    pub check_ns: u64,
    /// The base VLA's forward pass on this step: capture to its first chunk's arrival, ns.
    pub forward_ns: u64,
    /// Per purification stage: reached, resolved, re-runs made, time spent (ns).
    pub stages: [StageUse; 3],
}

/// One stage's part in one step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StageUse {
    pub reached: bool,
    pub resolved: bool,
    pub reruns: u32,
    pub elapsed_ns: u64,
}

/// The account as one decision carries it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct StepCost {
    /// Modelled cost of this step, forward passes.
    pub model: f64,
    /// Measured time of its purification stages, ns.
    pub measured_ns: u64,
    /// Modelled cost of the episode so far.
    pub episode_model: f64,
    /// Steps decided in the run.
    pub steps: u64,
    /// Triggered (r_t) steps in the run.
    pub triggers: u64,
    /// The hierarchy's modelled E[C] from the estimates so far.
    pub expected: f64,
    /// Its saving against always-on purification.
    pub saving: f64,
    /// E[C] of always-on purification (1 + C_purify).
    pub always_on: f64,
}

#[derive(Clone, Copy, Debug, Default)]
struct Tally {
    reached: u64,
    resolved: u64,
    reruns: u64,
    reruns_sq: u64,
    time_ns: u128,
}

/// Ground truth waiting for its step's decision, or decisions waiting for truth.
const BOOK: usize = 256;

#[derive(Clone, Copy, Debug, Default)]
struct Risk {
    truth_steps: u64,
    risky: u64,
    /// Risky and not triggered.
    missed: u64,
    /// Risky and judged `safe`.
    unflagged: u64,
    /// Triggered and not risky.
    false_alarms: u64,
}

/// What ground truth is scored against: (episode, step, triggered, flagged).
type Decided = (u64, u64, bool, bool);

/// The running account.
#[derive(Clone, Debug)]
pub struct CostAccount {
    costs: StageCosts,
    enabled: [bool; 3],
    steps: u64,
    triggered: u64,
    flagged: u64,
    purified: u64,
    check_ns: u128,
    forward_ns: u128,
    tally: [Tally; 3],
    realised: f64,
    episode: Option<u64>,
    episode_model: f64,
    decided: [Option<Decided>; BOOK],
    labels: [Option<(u64, u64, bool)>; BOOK],
    cursor: (usize, usize),
    risk: Risk,
}

/// An estimate with its standard error.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Estimate {
    pub value: f64,
    pub se: f64,
    pub n: u64,
}

fn proportion(k: u64, n: u64) -> Option<Estimate> {
    (n > 0).then(|| {
        let p = k as f64 / n as f64;
        Estimate {
            value: p,
            se: (p * (1.0 - p) / n as f64).sqrt(),
            n,
        }
    })
}

/// E[C] of a hierarchy: 1 + check + p_trigger · Σ_i C_i Π_{j<i} (1 − p_j).
pub fn hierarchy_cost(check: f64, p_trigger: f64, stages: &[(f64, f64)]) -> f64 {
    1.0 + check + p_trigger * chain(stages)
}

fn chain(stages: &[(f64, f64)]) -> f64 {
    let mut reach = 1.0;
    let mut sum = 0.0;
    for &(c, p) in stages {
        sum += reach * c;
        reach *= 1.0 - p;
    }
    sum
}

/// (always-on, adaptive, saving) of a single strategy costing `c` per purification.
pub fn single_strategy(check: f64, p_trigger: f64, c: f64) -> (f64, f64, f64) {
    let always = 1.0 + c;
    let adaptive = 1.0 + check + p_trigger * c;
    (always, adaptive, 1.0 - adaptive / always)
}

/// The modelled quantities at the current counts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Model {
    /// Share of steps that triggered (r_t): docs/ROUTER.md §4's p_trigger.
    pub p_trigger: Estimate,
    /// Share of steps that entered the hierarchy.
    pub p_purified: Estimate,
    /// Per stage: (cost C_i, p_i, its estimate when reached), disabled stages absent.
    pub stages: [Option<(f64, f64, Option<Estimate>)>; 3],
    pub mean_reruns: Option<Estimate>,
    pub expected: f64,
    pub expected_se: f64,
    /// E[C] with p_purified in place of p_trigger.
    pub expected_purified: f64,
    pub always_on: f64,
}

impl CostAccount {
    pub fn new(costs: &StageCosts, h: &Hierarchy) -> CostAccount {
        CostAccount {
            costs: costs.clone(),
            enabled: [h.repeat_max > 0, h.fallback, h.strong],
            steps: 0,
            triggered: 0,
            flagged: 0,
            purified: 0,
            check_ns: 0,
            forward_ns: 0,
            tally: [Tally::default(); 3],
            realised: 0.0,
            episode: None,
            episode_model: 0.0,
            decided: [None; BOOK],
            labels: [None; BOOK],
            cursor: (0, 0),
            risk: Risk::default(),
        }
    }

    fn stage_cost(&self, i: usize) -> f64 {
        [self.costs.repeat, self.costs.fallback, self.costs.strong][i]
    }

    /// Accounts one decided step; returns what its decision carries.
    pub fn record(&mut self, s: &StepSummary) -> StepCost {
        self.steps += 1;
        self.triggered += u64::from(s.triggered);
        self.flagged += u64::from(s.flagged);
        self.purified += u64::from(s.purified);
        self.check_ns += u128::from(s.check_ns);
        self.forward_ns += u128::from(s.forward_ns);
        let mut model = 1.0 + self.costs.check;
        let mut measured_ns = 0;
        for (i, u) in s.stages.iter().enumerate().filter(|(_, u)| u.reached) {
            let t = &mut self.tally[i];
            t.reached += 1;
            t.resolved += u64::from(u.resolved);
            t.reruns += u64::from(u.reruns);
            t.reruns_sq += u64::from(u.reruns) * u64::from(u.reruns);
            t.time_ns += u128::from(u.elapsed_ns);
            let units = if i == REPEAT {
                f64::from(u.reruns)
            } else {
                1.0
            };
            model += units * self.stage_cost(i);
            measured_ns += u.elapsed_ns;
        }
        self.realised += model;
        if self.episode != Some(s.episode) {
            self.episode = Some(s.episode);
            self.episode_model = 0.0;
        }
        self.episode_model += model;
        self.settle_decision((s.episode, s.step, s.triggered, s.flagged));
        let m = self.model();
        StepCost {
            model,
            measured_ns,
            episode_model: self.episode_model,
            steps: self.steps,
            triggers: self.triggered,
            expected: m.expected,
            saving: 1.0 - m.expected / m.always_on,
            always_on: m.always_on,
        }
    }

    /// The running account without a step of its own (a step refused while latched is not a
    /// purification decision and is not counted).
    pub fn peek(&self) -> StepCost {
        let m = self.model();
        StepCost {
            model: 0.0,
            measured_ns: 0,
            episode_model: self.episode_model,
            steps: self.steps,
            triggers: self.triggered,
            expected: m.expected,
            saving: 1.0 - m.expected / m.always_on,
            always_on: m.always_on,
        }
    }

    /// Ground truth for one step: whether it was risky.
    pub fn truth(&mut self, episode: u64, step: u64, risky: bool) {
        let hit = self
            .decided
            .iter_mut()
            .find(|d| matches!(d, Some((e, s, _, _)) if *e == episode && *s == step));
        match hit {
            Some(slot) => {
                let (triggered, flagged) = slot.map_or((false, false), |d| (d.2, d.3));
                *slot = None;
                self.score(risky, triggered, flagged);
            }
            None => {
                self.labels[self.cursor.1] = Some((episode, step, risky));
                self.cursor.1 = (self.cursor.1 + 1) % BOOK;
            }
        }
    }

    fn settle_decision(&mut self, d: Decided) {
        let (episode, step, triggered, flagged) = d;
        let hit = self
            .labels
            .iter_mut()
            .find(|l| matches!(l, Some((e, s, _)) if *e == episode && *s == step));
        match hit {
            Some(slot) => {
                let risky = slot.map(|(_, _, r)| r).unwrap_or(false);
                *slot = None;
                self.score(risky, triggered, flagged);
            }
            None => {
                self.decided[self.cursor.0] = Some(d);
                self.cursor.0 = (self.cursor.0 + 1) % BOOK;
            }
        }
    }

    fn score(&mut self, risky: bool, triggered: bool, flagged: bool) {
        let r = &mut self.risk;
        r.truth_steps += 1;
        r.risky += u64::from(risky);
        r.missed += u64::from(risky && !triggered);
        r.unflagged += u64::from(risky && !flagged);
        r.false_alarms += u64::from(!risky && triggered);
    }

    /// The modelled quantities from the counts so far (unreached stages count as unresolved).
    pub fn model(&self) -> Model {
        let none = Estimate {
            value: 0.0,
            se: 0.0,
            n: 0,
        };
        let p_t = proportion(self.triggered, self.steps).unwrap_or(none);
        let p_purified = proportion(self.purified, self.steps).unwrap_or(none);
        let rr = &self.tally[REPEAT];
        let mean_reruns = (rr.reached > 0).then(|| {
            let n = rr.reached as f64;
            let mean = rr.reruns as f64 / n;
            let var = (rr.reruns_sq as f64 / n - mean * mean).max(0.0);
            Estimate {
                value: mean,
                se: (var / n).sqrt(),
                n: rr.reached,
            }
        });
        let mut stages = [None; 3];
        let mut chain_in = [(0.0, 0.0); 3];
        let mut k = 0;
        for (i, (slot, t)) in stages.iter_mut().zip(&self.tally).enumerate() {
            if !self.enabled[i] {
                continue;
            }
            let est = proportion(t.resolved, t.reached);
            let p = est.map_or(0.0, |e| e.value);
            let c = if i == REPEAT {
                self.costs.repeat * mean_reruns.map_or(1.0, |m| m.value)
            } else {
                self.stage_cost(i)
            };
            *slot = Some((c, p, est));
            chain_in[k] = (c, p);
            k += 1;
        }
        let chain_in = &chain_in[..k];
        let h = chain(chain_in);
        let expected = 1.0 + self.costs.check + p_t.value * h;
        // Delta method: the estimates come from disjoint or nested samples; their covariances
        // are small next to their variances and are left out.
        let mut var = (h * p_t.se).powi(2);
        let mut pos = 0;
        for (i, s) in stages.iter().enumerate() {
            let Some((_, _, est)) = *s else {
                continue;
            };
            let dp = p_t.value * d_chain_dp(chain_in, pos);
            var += (dp * est.map_or(0.0, |e| e.se)).powi(2);
            if i == REPEAT {
                let dc = p_t.value * self.costs.repeat;
                var += (dc * mean_reruns.map_or(0.0, |m| m.se)).powi(2);
            }
            pos += 1;
        }
        Model {
            p_trigger: p_t,
            p_purified,
            stages,
            mean_reruns,
            expected,
            expected_se: var.sqrt(),
            expected_purified: 1.0 + self.costs.check + p_purified.value * h,
            always_on: 1.0 + h,
        }
    }

    /// The JSON-ready report.
    pub fn report(&self) -> CostReport {
        let m = self.model();
        let forward = match self.costs.vla_forward_ns {
            Some(ns) => Some((ns as f64, "configured")),
            None => (self.steps > 0 && self.forward_ns > 0)
                .then(|| (self.forward_ns as f64 / self.steps as f64, "attempt0")),
        };
        let mean_ns = |t: &Tally| (t.reached > 0).then(|| t.time_ns as f64 / t.reached as f64);
        let stages = (0..3)
            .map(|i| {
                let t = &self.tally[i];
                let (c, _, est) = m.stages[i].unwrap_or((self.stage_cost(i), 0.0, None));
                StageReport {
                    stage: NAMES[i],
                    enabled: self.enabled[i],
                    configured_cost: self.stage_cost(i),
                    modelled_cost: c,
                    reached: t.reached,
                    resolved: t.resolved,
                    p_resolved: est,
                    mean_reruns: (i == REPEAT).then_some(m.mean_reruns).flatten(),
                    mean_ns: mean_ns(t),
                    measured_cost: forward.zip(mean_ns(t)).map(|((f, _), ns)| ns / f),
                }
            })
            .collect::<Vec<_>>();
        let strategies = (0..3)
            .map(|i| {
                let c = stages[i].modelled_cost;
                let (always_on, adaptive, saving) =
                    single_strategy(self.costs.check, m.p_trigger.value, c);
                StrategyReport {
                    strategy: NAMES[i],
                    always_on,
                    adaptive,
                    saving,
                }
            })
            .collect();
        let measured_chain: Option<Vec<(f64, f64)>> = (0..3)
            .filter(|&i| self.enabled[i])
            .map(|i| {
                stages[i]
                    .measured_cost
                    .map(|c| (c, m.stages[i].map_or(0.0, |s| s.1)))
            })
            .collect();
        let check_mean = (self.steps > 0).then(|| self.check_ns as f64 / self.steps as f64);
        let measured_expected = forward
            .zip(measured_chain)
            .zip(check_mean)
            .map(|(((f, _), ch), check)| hierarchy_cost(check / f, m.p_trigger.value, &ch));
        let r = &self.risk;
        CostReport {
            steps: self.steps,
            triggered: self.triggered,
            flagged: self.flagged,
            purified: self.purified,
            p_trigger: m.p_trigger,
            p_purified: m.p_purified,
            stages,
            strategies,
            hierarchy: HierarchyReport {
                expected_cost: m.expected,
                expected_cost_se: m.expected_se,
                expected_cost_purified: m.expected_purified,
                always_on: m.always_on,
                saving: 1.0 - m.expected / m.always_on,
                realised_mean_cost: (self.steps > 0).then(|| self.realised / self.steps as f64),
                measured_expected_cost: measured_expected,
            },
            missed_risk: MissedRisk {
                truth_steps: r.truth_steps,
                risky: r.risky,
                missed: r.missed,
                rate: proportion(r.missed, r.risky),
                unflagged: r.unflagged,
                unflagged_rate: proportion(r.unflagged, r.risky),
                false_alarm_rate: proportion(r.false_alarms, r.truth_steps - r.risky),
            },
            measured: Measured {
                forward_ns: forward.map(|f| f.0),
                forward_from: forward.map_or("none", |f| f.1),
                check_mean_ns: check_mean,
            },
        }
    }
}

/// ∂ chain / ∂ p_j: −Σ_{i>j} C_i Π_{l<i, l≠j} (1 − p_l).
fn d_chain_dp(stages: &[(f64, f64)], j: usize) -> f64 {
    let mut reach = 1.0;
    let mut d = 0.0;
    for (i, &(c, p)) in stages.iter().enumerate() {
        if i > j {
            d -= reach * c;
        }
        if i != j {
            reach *= 1.0 - p;
        }
    }
    d
}

/// The cost report, rendered as JSON by `vigil router --report`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CostReport {
    pub steps: u64,
    /// Steps with r_t.
    pub triggered: u64,
    /// Steps whose first attempt was not judged `safe`.
    pub flagged: u64,
    /// Steps sent to purification.
    pub purified: u64,
    /// triggered / steps: the p_trigger of docs/ROUTER.md §4's model.
    pub p_trigger: Estimate,
    /// purified / steps: the share that entered the hierarchy.
    pub p_purified: Estimate,
    pub stages: Vec<StageReport>,
    pub strategies: Vec<StrategyReport>,
    pub hierarchy: HierarchyReport,
    pub missed_risk: MissedRisk,
    pub measured: Measured,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StageReport {
    pub stage: &'static str,
    pub enabled: bool,
    pub configured_cost: f64,
    /// C_i of the model (the repeat stage: per re-run cost × mean re-runs).
    pub modelled_cost: f64,
    pub reached: u64,
    pub resolved: u64,
    pub p_resolved: Option<Estimate>,
    pub mean_reruns: Option<Estimate>,
    pub mean_ns: Option<f64>,
    /// mean_ns in forward passes.
    pub measured_cost: Option<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StrategyReport {
    pub strategy: &'static str,
    pub always_on: f64,
    pub adaptive: f64,
    pub saving: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct HierarchyReport {
    pub expected_cost: f64,
    pub expected_cost_se: f64,
    /// E[C] with p_purified for p_trigger: what the steps sent to the hierarchy cost.
    pub expected_cost_purified: f64,
    pub always_on: f64,
    pub saving: f64,
    /// Mean of the steps' own modelled costs (equals `expected_cost_purified` unless steps
    /// end early: alarms, refusals, deadlines).
    pub realised_mean_cost: Option<f64>,
    /// E[C] with measured stage costs.
    pub measured_expected_cost: Option<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MissedRisk {
    pub truth_steps: u64,
    pub risky: u64,
    /// Risky steps that did not trigger (r_t false).
    pub missed: u64,
    /// missed / risky: the missed-risk rate of docs/ROUTER.md §4.
    pub rate: Option<Estimate>,
    /// Risky steps judged `safe` at their check.
    pub unflagged: u64,
    /// unflagged / risky.
    pub unflagged_rate: Option<Estimate>,
    /// Triggered safe steps / safe steps.
    pub false_alarm_rate: Option<Estimate>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Measured {
    pub forward_ns: Option<f64>,
    /// `configured`, `attempt0` (the base VLA's mean capture-to-first-chunk time) or `none`.
    pub forward_from: &'static str,
    pub check_mean_ns: Option<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_formulas_of_design_section_four() {
        // Table 2 costs, 20 % risky: adaptive repeat = 1 + 0.05 + 0.2 × 1.
        let (always, adaptive, saving) = single_strategy(0.05, 0.2, 1.0);
        assert_eq!((always, adaptive), (2.0, 1.25));
        assert!((saving - 0.375).abs() < 1e-12);
        let e = hierarchy_cost(0.05, 0.2, &[(1.0, 0.5), (0.25, 0.4), (3.0, 0.9)]);
        let by_hand = 1.0 + 0.05 + 0.2 * (1.0 + 0.5 * (0.25 + 0.6 * 3.0));
        assert!((e - by_hand).abs() < 1e-12);
    }

    #[test]
    fn the_chain_derivative_matches_a_finite_difference() {
        let s = [(1.0, 0.5), (0.25, 0.4), (3.0, 0.9)];
        for j in 0..3 {
            let mut t = s;
            t[j].1 += 1e-6;
            let fd = (chain(&t) - chain(&s)) / 1e-6;
            assert!((fd - d_chain_dp(&s, j)).abs() < 1e-4, "{j}: {fd}");
        }
    }
}
